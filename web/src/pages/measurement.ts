// A measurement, live: state, progress per loop and light, frames, faults, its jobs; pause, resume, abort.
//
// The stream: measurement:<id> replayed from its first event (so the grid is whole after a reload), and
// rig:<id> live only (interlocks, the daemon's connection).

import { describe, get, type JobDetail, type Measurement, type MeasurementCreate, type MeasurementDetail, post }
  from "../api";
import { navigate } from "../router";
import { fmtDate, h, link, notice, plural, rich, table } from "../dom";
import { EventLog, eventLine } from "../event-log";
import { attemptsText, measurementFailure, resumable } from "../failures";
import { captured, captureFraction, captureText, processing, stageName } from "../progress";
import type { Cleanup, Params } from "../router";
import { can } from "../session";
import { type StreamEvent, subscribe } from "../sse";

const ENDED = new Set(["completed", "failed", "aborted"]);
const CAPTURING = new Set(["pending", "capturing", "paused"]);

/** Steps seen per (loop, light): frames and attempts of each; drawn as a loop x light grid. */
class ProgressGrid {
  readonly el = h("div", { id: "progress-grid", class: "grid" });
  private readonly cells = new Map<string, { frames: number; attempts: number; fault: boolean }>();
  private loops = new Set<number>();
  private lights = new Set<number>();

  step(data: Record<string, unknown>, fault: boolean): void {
    const loop = Number(data.loop);
    const light = Number(data.light);
    if (!Number.isInteger(loop) || !Number.isInteger(light)) return;
    const key = `${loop}:${light}`;
    const cell = this.cells.get(key) ?? { frames: 0, attempts: 0, fault: false };
    if (fault) cell.fault = true;
    else Object.assign(cell, { frames: Number(data.frames) || 0, attempts: Number(data.attempts) || 1, fault: false });
    this.cells.set(key, cell);
    this.loops.add(loop);
    this.lights.add(light);
  }

  draw(): void {
    const lights = [...this.lights].sort((a, b) => a - b);
    const rows = [...this.loops].sort((a, b) => a - b).map((loop) => h("tr", {}, h("th", {}, `loop ${loop}`),
      ...lights.map((light) => {
        const cell = this.cells.get(`${loop}:${light}`);
        const cls = !cell ? "cell" : cell.fault ? "cell fault" : cell.frames ? "cell done" : "cell";
        const what = cell ? `loop ${loop}, light ${light}: ${plural(cell.frames, "frame")}, ` +
                            `${plural(cell.attempts, "attempt")}${cell.fault ? ", fault" : ""}` : "";
        return h("td", { class: cls, title: what, "aria-label": what || `loop ${loop}, light ${light}: not yet` });
      })));
    this.el.replaceChildren(lights.length ? h("table", {},
      h("thead", {}, h("tr", {}, h("th", {}, ""), ...lights.map((l) => h("th", {}, String(l))))),
      h("tbody", {}, ...rows)) : h("p", { class: "hint" }, "No step captured yet."));
  }

  get doneSteps(): number {
    return [...this.cells.values()].filter((c) => c.frames > 0).length;
  }

  get frames(): number {
    return [...this.cells.values()].reduce((sum, c) => sum + c.frames, 0);
  }
}

/** The calibration its processing used (the pipeline.calibrate job's result), each linked to the rig's list. */
async function calibrationUsed(m: MeasurementDetail, jobId: number): Promise<HTMLElement> {
  const job = await get<JobDetail>(`/jobs/${jobId}`);
  const found = (job.result?.calibrations ?? {}) as Record<string, { calibration_id?: number | null;
    version?: number | null; source?: string }>;
  const parts = Object.entries(found).map(([kind, c]) => {
    const what = `${kind} ${c.version ? `v${c.version}` : "(not stored)"}`;
    const from = c.source === "session" ? " (calibrated from this session's captures)" : "";
    return c.calibration_id && m.rig_id ? [link(`/rigs/${m.rig_id}#calibration-${c.calibration_id}`, what), from]
                                        : [what, from];
  });
  return h("span", {}, "Calibration used: ", ...parts.flatMap((p, i) => [i ? ", " : "", ...p]),
           " (", link(`/jobs/${jobId}`, `job #${jobId}`), ").");
}

export async function measurementPage(root: HTMLElement, params: Params): Promise<Cleanup | void> {
  const id = encodeURIComponent(params.id);
  let m: MeasurementDetail;
  try {
    m = await get<MeasurementDetail>(`/measurements/${id}`);
  } catch (error) {
    root.append(link("/rigs", "Rigs"), notice("error", describe(error, "cannot load the measurement")));
    return;
  }
  const state = h("p", { id: "measurement-state", class: "status" });
  const bar = h("progress", { id: "measurement-progress", max: 1, value: captureFraction(m),
                              "aria-label": "capture" });
  const counts = h("p", { id: "measurement-counts", class: "hint" });
  const processingBar = h("progress", { id: "processing-progress", max: 1, value: 0, hidden: true,
                                        "aria-label": "processing" });
  const processingText = h("p", { id: "processing-counts", class: "hint", hidden: true });
  const calibration = h("p", { id: "measurement-calibration", class: "hint", hidden: true });
  let calibrationJob: number | null = null;
  const interlock = h("p", { id: "measurement-interlock" });
  const faults = h("ul", { id: "measurement-faults", class: "warnings" });
  const log = new EventLog();
  const jobs = h("div", { id: "measurement-jobs" });
  const live = h("p", { id: "measurement-live", class: "hint" });
  const message = h("div", {});
  const grid = new ProgressGrid();
  const controls = h("div", { id: "measurement-controls", class: "buttons" });
  const failure = h("section", { id: "measurement-failure", class: "card", hidden: true });

  function control(command: "pause" | "resume" | "abort"): HTMLButtonElement {
    const button = h("button", { type: "button", id: `measurement-${command}` }, command);
    button.addEventListener("click", async () => {
      if (command === "abort" && !confirm("Abort this measurement? The captured steps are kept.")) return;
      button.disabled = true;
      try {
        const reply = await post<{ measurement: Measurement }>(`/measurements/${id}/${command}`);
        Object.assign(m, reply.measurement);
        message.replaceChildren(notice("info", `${command} sent; it takes effect at the next step boundary`));
        draw();
      } catch (error) {
        message.replaceChildren(notice("error", describe(error, `${command} failed`)));
      } finally {
        button.disabled = false;
      }
    });
    return button;
  }

  /** Re-run: a new measurement of the same material on the same rig with the same plan. */
  function rerun(): HTMLButtonElement {
    const button = h("button", { type: "button", id: "measurement-rerun" }, "Re-run");
    button.addEventListener("click", async () => {
      if (!confirm("Measure this sample again from the start? Put it back on the rig first.")) return;
      button.disabled = true;
      try {
        const body = { material_id: m.material_id, rig_id: m.rig_id, plan: m.plan } as MeasurementCreate;
        const started = await post<Measurement>("/measurements", body);
        navigate(`/measurements/${started.id}`);
      } catch (error) {
        message.replaceChildren(notice("error", describe(error, "re-run failed")));
        button.disabled = false;
      }
    });
    return button;
  }

  /** Why it failed, where, the faults the rig reported, and what to do next. */
  function drawFailure(): void {
    const why = measurementFailure(m);
    failure.hidden = !why;
    if (!why) return;
    const seen = faults.children.length;
    failure.replaceChildren(h("h2", {}, "Why it failed"),
      h("p", { id: "failure-stage" }, why.stage), h("p", { id: "failure-cause" }, rich(why.cause)),
      h("p", { id: "failure-faults" }, seen ? `The rig reported ${plural(seen, "fault")} during the capture, listed ` +
        "under Faults below." : "The rig reported no fault at a step before it stopped."),
      h("p", { id: "failure-next" }, h("strong", {}, "What to do next: "), rich(why.next)));
  }

  /** Once its calibrate job has succeeded: which calibration the processing used (fetched once). */
  function drawCalibration(): void {
    const job = m.jobs.find((j) => j.kind === "pipeline.calibrate" && j.state === "succeeded");
    if (!job || job.id === calibrationJob) return;
    calibrationJob = job.id;
    void calibrationUsed(m, job.id).then((text) => {
      calibration.replaceChildren(text);
      calibration.hidden = false;
    }).catch(() => { calibrationJob = null; });
  }

  function draw(): void {
    state.className = `status state-${m.state}`;
    state.replaceChildren(`${m.state}`, m.error ? rich(` - ${m.error}`) : "");
    bar.value = captureFraction(m);
    const live = grid.doneSteps || !captured(m)
      ? `${plural(grid.doneSteps, "step")} and ${plural(grid.frames, "frame")} seen live` : "";
    counts.replaceChildren(captureText(m, live));
    const processed = processing(m);
    processingBar.hidden = processingText.hidden = !processed;
    processingBar.value = m.progress;
    processingText.replaceChildren(processed?.text ?? "");
    drawCalibration();
    // A capture that failed on the rig (not in processing) continues from its journal: resume; otherwise re-run.
    const allowed = !can("rig:control") ? [] : resumable(m) ? ["resume"] : ENDED.has(m.state) ? [] :
      m.state === "paused" ? ["resume", "abort"] : m.state === "processing" ? [] : ["pause", "abort"];
    const again = can("rig:control") && m.state === "failed" && !resumable(m) && m.rig_id !== null;
    controls.replaceChildren(...allowed.map((c) => control(c as "pause" | "resume" | "abort")),
      ...(again ? [rerun()] : []));
    drawFailure();
    jobs.replaceChildren(m.jobs.length ? table(["Job", "Stage", "State", "Progress", "Attempts", "Error"],
      m.jobs.map((j) => [link(`/jobs/${j.id}`, `#${j.id}`), h("span", { title: stageName(j.kind) }, j.kind),
                         j.state, `${Math.round(100 * j.progress)}%`, attemptsText(j), rich(j.error ?? "")]),
      { id: "measurement-job-table" })
      : h("p", { class: "hint" }, "No processing job yet (they start when the capture is complete)."));
    grid.draw();
  }

  root.append(h("p", {}, m.rig_id ? link(`/rigs/${m.rig_id}`, "Back to the rig") : link("/rigs", "Rigs")),
    h("h1", {}, `Measurement #${m.id}`),
    h("p", { id: "measurement-links" }, "Material ", h("a", { id: "measurement-material",
                                                              href: `/materials/${m.material_id}`, "data-route": true },
                                                     m.material_name),
      m.rig_id ? ", on " : "",
      m.rig_id ? h("a", { id: "measurement-rig", href: `/rigs/${m.rig_id}`, "data-route": true },
                   `rig ${m.rig_name ?? `#${m.rig_id}`}`) : "",
      `, plan ${String(m.plan.name ?? "measurement")}, by ${m.operator ?? "-"}, created ${fmtDate(m.created_at)}`),
    h("section", { class: "card" }, state, counts, bar, processingText, processingBar, calibration, interlock,
      controls, message, live), failure,
    h("h2", {}, "Progress per loop and light"), grid.el,
    h("h2", {}, "Faults"), faults, h("h2", {}, "Jobs"), jobs,
    h("p", { class: "hint" }, link(`/jobs?measurement_id=${m.id}`, "These jobs in the jobs list"), " (retry, cancel)."), h("h2", {}, "Events"), log.el);
  draw();

  let refetch: ReturnType<typeof setTimeout> | null = null;
  const reload = () => {
    refetch ??= setTimeout(async () => {
      refetch = null;
      try {
        m = await get<MeasurementDetail>(`/measurements/${id}`);
        draw();
      } catch (error) {
        message.replaceChildren(notice("error", describe(error, "cannot refresh")));
      }
    }, 300);
  };

  function showRig(d: Record<string, unknown>, what: string): void {
    if (what === "state") {
      interlock.replaceChildren(d.state === "suspended" ? notice("error", `Suspended: ${d.reason ?? "interlock"}`)
        : "");
    } else if (what === "connection") {
      interlock.replaceChildren(d.state === "unreachable"
        ? notice("error", `The rig daemon is unreachable: ${d.message ?? ""}`) : "");
    }
  }

  function onEvent(event: StreamEvent): void {
    const d = event.data;
    const what = String(d.event ?? event.type);
    showRig(d, what);  // the rig's state: suspended by an interlock, or out of reach
    if (String(d.channel ?? "").startsWith("rig:")) return;  // the rig's own channel: only that
    if (what === "progress") grid.step(d, false);
    if (what === "fault") {
      grid.step(d, true);
      faults.append(eventLine(event));
    }
    if (typeof d.done === "number" && typeof d.total === "number" && d.total > 0 && event.type !== "job" &&
        CAPTURING.has(m.state) && !captured(m)) {  // after the capture, progress is the processing's share
      m.progress = Math.max(m.progress, Math.min(1, d.done / d.total));
    }
    log.add(event);
    // a state change (the rig's, or the measurement's own: type measurement without an event) or a job's
    if (what === "state" || event.type === "job" || (event.type === "measurement" && d.event === undefined)) reload();
    draw();
  }

  const status = (s: string) => live.replaceChildren(s === "live" ? "following live" : s);
  const streams = [subscribe([`measurement:${m.id}`], { onEvent, onStatus: status }, 0)];
  if (m.rig_id) streams.push(subscribe([`rig:${m.rig_id}`], { onEvent }));
  return () => {
    streams.forEach((s) => s.close());
    if (refetch) clearTimeout(refetch);
  };
}
