// Rigs: each one's state and interlocks (GET /api/v1/rigs, /rigs/{id}/status); a rig's page starts a measurement.

import {
  ApiError, type Calibration, type CalibrationPage, type CalibrationRun, type CalibrationRunPage, describe, get,
  type Job, type Material, type MaterialPage, type Measurement, type MeasurementDetail, type MeasurementPage, post,
  type Rig, type RigPage, type RigStatus,
} from "../api";
import { fill, fmtDate, fmtPercent, fmtTime, h, link, notice, rich, table } from "../dom";
import { usedByCell } from "./calibration";
import { progressCell } from "../progress";
import { navigate, type Cleanup, type Params } from "../router";
import { can } from "../session";
import { subscribe } from "../sse";

const STATUS_POLL_MS = 5000;

/** The status cell of a rig: state, steps, interlocks; an unreachable daemon says so. */
export function statusView(status: RigStatus | ApiError): HTMLElement {
  if (status instanceof ApiError) {
    const text = status.unavailable ? "status not available on this server" : status.message;
    return h("span", { class: "rig-state state-unreachable", title: text.replaceAll("`", "") },
      status.status === 503 || status.status === 504 ? "unreachable" : "unknown", h("small", {}, " ", rich(text)));
  }
  return h("span", { class: `rig-state state-${status.state}` }, status.state,
    status.total ? h("small", {}, ` ${status.done ?? 0}/${status.total} steps`) : null,
    status.interlocks.length ? h("span", { class: "interlocks" },
      ...status.interlocks.map((i) => h("span", { class: "interlock" }, i))) : null,
    status.message ? h("small", {}, " ", rich(status.message)) : null);
}

async function statusOf(rigId: number): Promise<RigStatus | ApiError> {
  try {
    return await get<RigStatus>(`/rigs/${rigId}/status`);
  } catch (error) {
    return error instanceof ApiError ? error : new ApiError(0, "network", String(error));
  }
}

export async function rigsPage(root: HTMLElement): Promise<Cleanup | void> {
  root.append(h("h1", {}, "Rigs"));
  let rigs: Rig[];
  try {
    rigs = (await get<RigPage>("/rigs", { limit: 200 })).items;
  } catch (error) {
    root.append(notice(error instanceof ApiError && error.unavailable ? "unavailable" : "error",
                       describe(error, "cannot list rigs")));
    return;
  }
  if (!rigs.length) {
    root.append(notice("info", "No rig is registered (an admin adds one with POST /api/v1/rigs)."));
    return;
  }
  const cells = new Map<number, HTMLElement>();
  const busy = new Map<number, HTMLElement>();
  root.append(table(["Rig", "Daemon", "State and interlocks", "Measuring now"], rigs.map((rig) => {
    const cell = h("span", {}, "asking...");
    cells.set(rig.id, cell);
    busy.set(rig.id, h("span", { class: "rig-now" }));
    return [link(`/rigs/${rig.id}`, rig.name, rig.simulated ? " (simulated)" : ""),
            `${rig.daemon_host}:${rig.daemon_port}`, cell, busy.get(rig.id)];
  }), { id: "rig-table" }));
  const refreshOpen = async () => {
    const [open, runs] = await Promise.all([openMeasurements().catch(() => null), runningCalibrations()]);
    if (!open) return;  // the state column still says what the daemons do
    for (const [rigId, cell] of busy) {
      const here = open.filter((m) => m.rig_id === rigId);
      const calibrating = runs.filter((r) => r.rig_id === rigId);
      fill(cell, ...(here.length || calibrating.length ? [
        ...calibrating.flatMap((r, i) => [i ? "; " : "", link(`/rigs/${rigId}#calibration-run-${r.id}`,
          capitalised(runKinds(r))), `, ${r.stage}, ${fmtPercent(r.progress, 0)} done`]),
        ...here.flatMap((m, i) => [i || calibrating.length ? "; " : "", link(`/measurements/${m.id}`, `#${m.id}`),
          ` ${calibrationPlanName(m) ?? String(m.plan.name ?? "measurement")}, ${m.state}, ${progressCell(m)}`])]
        : ["-"]));
    }
  };
  const refresh = () => {
    rigs.forEach(async (rig) => cells.get(rig.id)!.replaceChildren(statusView(await statusOf(rig.id))));
    void refreshOpen();
  };
  refresh();
  const timer = setInterval(refresh, STATUS_POLL_MS);
  return () => clearInterval(timer);
}

/** Find the material by exact name, or create it (POST /api/v1/materials). */
async function materialFor(name: string, paintCode: string): Promise<Material> {
  const page = await get<MaterialPage>("/materials", { q: name, limit: 200 });
  const same = page.items.find((m) => m.name === name);
  if (same) return same;
  return post<Material>("/materials", { name, paint_code: paintCode || null });
}

interface StartForm {
  el: HTMLElement;
  button: HTMLButtonElement;
  /** What Start would use (the calibration in force) and what holds it. */
  uses: HTMLElement;
}

function startForm(rig: Rig): StartForm {
  const message = h("div", { id: "start-message" });
  const material = h("input", { id: "start-material", name: "material", required: true,
                                placeholder: "sample name (new or existing)" });
  const paintCode = h("input", { id: "start-paint-code", name: "paint_code", placeholder: "paint code (new only)" });
  const plan = h("select", { id: "start-plan", name: "plan" },
    ...["measurement", "led-board", "exposure-series"].map((p) => h("option", { value: p }, p)));
  const lights = h("input", { id: "start-lights", name: "lights", placeholder: "all, or e.g. 0,1,2" });
  const uses = h("div", { id: "start-uses" });
  const start = h("button", { type: "submit" }, "Start");
  const form = h("form", { id: "start-form", class: "card" }, h("h2", {}, "Start a measurement"), uses,
    h("label", {}, "Sample", material), h("label", {}, "Paint code", paintCode), h("label", {}, "Plan", plan),
    h("label", {}, "Lights", lights), start);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const button = start;
    button.disabled = true;
    message.replaceChildren(notice("info", "Starting..."));
    try {
      const chosen = lights.value.trim() ? lights.value.split(",").map((v) => Number(v.trim())) : null;
      if (chosen && chosen.some((v) => !Number.isInteger(v) || v < 0)) {
        throw new Error("lights are non-negative integers separated by commas");
      }
      const sample = await materialFor(material.value.trim(), paintCode.value.trim());
      const body = { material_id: sample.id, rig_id: rig.id,
                     plan: { name: plan.value, ...(chosen && plan.value === "measurement" ? { lights: chosen } : {}) } };
      const started = await post<Measurement>("/measurements", body);
      navigate(`/measurements/${started.id}`);
    } catch (error) {
      message.replaceChildren(notice("error", describe(error, "not started")));
    } finally {
      button.disabled = busy(form);
    }
  });
  return { el: h("div", {}, form, message), button: start, uses };
}

/** The form is held while a capture has the rig (data-busy, set by drawStart). */
function busy(form: HTMLElement): boolean {
  return form.dataset.busy === "true";
}

const CALIBRATION_KINDS = ["geometric", "radiometric"] as const;
type CalibrationKind = (typeof CALIBRATION_KINDS)[number];
/** The plans that capture a calibration, and which (rig_driver/plan.py). */
const CALIBRATION_PLANS: Record<string, string> = {
  "led-board": "geometric calibration (the LED board)",
  "exposure-series": "radiometric calibration (the exposure series)",
};
const CAPTURING = new Set(["pending", "capturing", "paused"]);
const OPEN = new Set([...CAPTURING, "processing"]);

/** "the geometric calibration (the LED board)" for a calibration plan's measurement, else undefined. */
function calibrationPlanName(m: Measurement): string | undefined {
  const name = CALIBRATION_PLANS[String(m.plan.name)];
  return name && `the ${name}`;
}

function capitalised(text: string): string {
  return text.charAt(0).toUpperCase() + text.slice(1);
}

/** Every open measurement of every rig: one call per open state (the list filters by one state). */
async function openMeasurements(): Promise<Measurement[]> {
  const pages = await Promise.all([...OPEN].map((state) => get<MeasurementPage>("/measurements",
                                                                               { state, limit: 200 })));
  return pages.flatMap((p) => p.items);
}

/** The newest version of one kind: the list is by version, so the last item of the page of one (at most two
 * calls, however many versions the rig has). */
async function newestCalibration(rigId: number, kind: string): Promise<Calibration | undefined> {
  const path = `/rigs/${rigId}/calibrations`;
  const first = await get<CalibrationPage>(path, { kind, limit: 1 });
  if (first.total <= 1) return first.items[0];
  return (await get<CalibrationPage>(path, { kind, limit: 1, offset: first.total - 1 })).items[0];
}

/** The version in force now, or null (404: none is). */
async function inForce(rigId: number, kind: CalibrationKind): Promise<Calibration | null> {
  try {
    return await get<Calibration>(`/rigs/${rigId}/calibrations/in-force`, { kind });
  } catch (error) {
    if (error instanceof ApiError && error.status === 404 && !error.unavailable) return null;
    throw error;
  }
}

/** What the rig holds now: its calibrations and open measurements, read together. */
interface RigRecords {
  latest: Calibration[];
  inForce: Record<CalibrationKind, Calibration | null>;
  open: Measurement[];
  recent: Measurement[];
  /** pipeline.calibrate jobs computing a calibration from a measurement's session (none is in force). */
  computing: Job[];
  /** Calibrations under way outside the pipeline, as their clients report them (paintlab demo's). */
  runs: CalibrationRun[];
  /** The newest calibration run, when it ended without its files (failed, cancelled, timed out) and no
   * calibration was stored since. */
  ended: CalibrationRun | null;
  /** Who used each calibration in `latest` ("3 measurements", linked). */
  usedBy: HTMLElement[];
}

const MAX_PROCESSING_LOOKED_AT = 3;  // a rig processes one or two measurements at a time

/** With a kind not in force, a processing measurement's pipeline.calibrate job computes it from the session. */
async function computingJobs(open: Measurement[], missing: boolean): Promise<Job[]> {
  if (!missing) return [];  // with both in force, the job only looks them up
  const processing = open.filter((m) => m.state === "processing").slice(0, MAX_PROCESSING_LOOKED_AT);
  const details = await Promise.all(processing.map((m) => get<MeasurementDetail>(`/measurements/${m.id}`)));
  return details.flatMap((m) => m.jobs.filter((j) => j.kind === "pipeline.calibrate" &&
                                                   (j.state === "running" || j.state === "queued")));
}

/** Every rig's calibrations under way outside the pipeline (none where the server has none). */
async function runningCalibrations(): Promise<CalibrationRun[]> {
  try {
    return (await get<CalibrationRunPage>("/calibration-runs", { state: "running", limit: 200 })).items;
  } catch {
    return [];  // the rig list still says what each rig measures
  }
}

/** The rig's newest calibration run, under way or ended (one runs at a time), or null. */
async function newestRun(rigId: number): Promise<CalibrationRun | null> {
  try {
    return (await get<CalibrationRunPage>(`/rigs/${rigId}/calibration-runs`, { limit: 1 })).items[0] ?? null;
  } catch (error) {
    if (error instanceof ApiError && error.unavailable) return null;
    throw error;
  }
}

async function records(rigId: number): Promise<RigRecords> {
  const [latest, recent, run] = await Promise.all([
    Promise.all(CALIBRATION_KINDS.map((kind) => newestCalibration(rigId, kind))),
    get<MeasurementPage>("/measurements", { rig_id: rigId, limit: 20 }), newestRun(rigId)]);
  // a kind without any version has none in force: no call (and no 404 in the browser's console)
  const forced = await Promise.all(CALIBRATION_KINDS.map((kind, i) => latest[i] ? inForce(rigId, kind) : null));
  const open = recent.items.filter((m) => OPEN.has(m.state));
  const stored = latest.filter((c): c is Calibration => c !== undefined);
  const [computing, usedBy] = await Promise.all([computingJobs(open, forced.some((c) => c === null)),
                                                 Promise.all(stored.map(usedByCell))]);
  return { latest: stored, inForce: { geometric: forced[0], radiometric: forced[1] }, open,
           recent: recent.items.slice(0, 10), computing, runs: run?.state === "running" ? [run] : [],
           ended: run && ENDED_BADLY.has(run.state) && !stored.some((c) => Date.parse(c.created_at) > Date.parse(run.finished_at ?? ""))
             ? run : null, usedBy };  // until a calibration is stored after it
}

/** The newest calibration of each kind (the one in force unless a later valid_from is still to come). */
function calibrationTable(r: RigRecords): HTMLElement {
  const running = r.open.some((m) => calibrationPlanName(m)) || r.computing.length > 0 || r.runs.length > 0;
  if (!r.latest.length) {
    return notice("info", running ? "No calibration is stored yet: the one in progress (above) is the first."
                                  : "No calibration yet: processing needs a geometric and a radiometric one.");
  }
  const el = table(["Kind", "Version", "Valid from", "Cameras", "Computed by", "Used by"], r.latest.map((c, i) =>
    [c.kind, link(`/calibrations/${c.id}`, `v${c.version}`), fmtDate(c.valid_from), String(c.summary?.cameras ?? "-"),
     c.job_id ? link(`/jobs/${c.job_id}`, `job #${c.job_id}`) : "uploaded", r.usedBy[i]]), { id: "rig-calibrations" });
  el.querySelectorAll("tbody tr").forEach((row, i) => (row.id = `calibration-${r.latest[i].id}`));
  return el;
}

const ENDED_BADLY = new Set(["failed", "cancelled", "timed_out"]);
const ENDED_WORDS: Record<string, string> = { failed: "failed", cancelled: "was cancelled", timed_out: "was given up" };

/** A calibration run that ended without storing its files: when, and why (the client's or the server's words). */
function endedRunView(run: CalibrationRun): HTMLElement {
  return h("div", { id: "calibration-run-ended", class: "notice error", role: "status" },
    h("p", {}, `The last calibration of this rig (${runKinds(run)}${run.operator ? `, by ${run.operator}` : ""}, `
      + `started ${fmtDate(run.started_at)}) ${ENDED_WORDS[run.state] ?? run.state} at ${fmtDate(run.finished_at)}, `
      + `at "${run.stage}"`, run.message ? ": " : "", run.message ? rich(run.message) : "",
      ". Nothing of it was stored; calibrate again."));
}

/** "the geometric and radiometric calibration" a run computes. */
function runKinds(run: CalibrationRun): string {
  return `the ${run.kinds.join(" and ")} calibration`;
}

/** A calibration run as its client reports it: what, who, the stage and its share done, when last heard from. */
function runView(run: CalibrationRun): HTMLElement {
  return h("div", { class: "calibration-run", id: `calibration-run-${run.id}` },
    h("p", {}, `${capitalised(runKinds(run))}, computed outside the pipeline${run.operator ? ` by ${run.operator}` : ""}`
      + ` since ${fmtTime(run.started_at)}: `, h("strong", { class: "calibration-stage" }, run.stage),
      `, ${fmtPercent(run.progress, 0)} done.`),
    h("progress", { max: 1, value: run.progress, "aria-label": `calibration run ${run.id}` }),
    h("p", { class: "hint" }, `Last heard from ${fmtTime(run.updated_at)}; without word it is given up at `
      + `${fmtTime(run.expires_at)}. It is in force once its files are uploaded.`));
}

/** A calibration under way: a calibration plan's capture on the rig, its processing, or a client's run. */
function calibrationProgress(r: RigRecords): HTMLElement | null {
  const running = r.open.filter((m) => calibrationPlanName(m));
  if (!running.length && !r.computing.length && !r.runs.length) return null;
  return h("section", { id: "calibration-progress", class: "card" }, h("h2", {}, "Calibration in progress"),
    ...r.runs.map(runView),
    ...running.map((m) => h("div", { class: "calibration-run" },
      h("p", {}, `${capitalised(calibrationPlanName(m)!)}: `,
        link(`/measurements/${m.id}`, `measurement #${m.id}`),
        `, ${m.state}, ${progressCell(m)}.`),
      h("progress", { max: 1, value: m.progress, "aria-label": `measurement ${m.id}` }))),
    ...r.computing.map((j) => h("div", { class: "calibration-run" },
      h("p", {}, link(`/jobs/${j.id}`, `Job #${j.id}`), " computes the rig's calibration from the session of ",
        link(`/measurements/${j.measurement_id}`, `measurement #${j.measurement_id}`),
        `: ${j.state}, ${fmtPercent(j.progress, 0)} done.`),
      h("progress", { max: 1, value: j.progress, "aria-label": `job ${j.id}` }))));
}

function calibrationWords(kind: CalibrationKind, c: Calibration | null): string {
  return c ? `the ${kind} calibration v${c.version} (in force since ${fmtDate(c.valid_from)})`
           : `no ${kind} calibration (none is in force)`;
}

/** What Start would use, and what holds it: a capture on the rig, or a calibration not in force yet. */
function drawStart(form: StartForm, r: RigRecords): void {
  const capture = r.open.find((m) => CAPTURING.has(m.state));
  const computing = r.open.find((m) => m.state === "processing" && calibrationPlanName(m))?.id ??
    r.computing[0]?.measurement_id;
  const missing = CALIBRATION_KINDS.filter((k) => !r.inForce[k]);
  const run = r.runs[0];
  const held = capture !== undefined || run !== undefined;
  const formEl = form.button.form!;
  formEl.dataset.busy = String(held);
  form.button.disabled = held;
  fill(form.uses,
    h("p", { id: "start-calibration" }, `Start would use ${calibrationWords("geometric", r.inForce.geometric)} and `
      + `${calibrationWords("radiometric", r.inForce.radiometric)}.`),
    missing.length ? h("p", { class: "hint" }, `Without a ${missing.join(" and a ")} calibration in force, processing `
      + "calibrates from the session's own calibration captures (plans led-board and exposure-series) and fails "
      + "without them: capture or upload them first.") : null,
    computing ? h("p", { class: "hint" }, "The calibration being computed from ",
      link(`/measurements/${computing}`, `measurement #${computing}`),
      " is not in force yet: a measurement started now uses what is in force now.") : null,
    capture ? notice("info", `The rig is busy with measurement #${capture.id}, ${capture.state}${
      calibrationPlanName(capture) ? `: ${calibrationPlanName(capture)}` : ""}. Start is possible when it has ended.`)
      : null,
    run ? notice("info", `The rig is being calibrated (${runKinds(run)}: ${run.stage}, ${fmtPercent(run.progress, 0)}`
      + " done). Start is held until it is stored, so that the measurement uses the new calibration rather than "
      + "what is in force now.") : null);
}

function recentMeasurements(r: RigRecords): HTMLElement {
  if (!r.recent.length) return h("p", { class: "hint" }, "No measurement on this rig yet.");
  return table(["Measurement", "Material", "Plan", "State", "Progress", "Operator", "Created"], r.recent.map((m) => [
    link(`/measurements/${m.id}`, `#${m.id}`), link(`/materials/${m.material_id}`, m.material_name),
    String(m.plan.name ?? "measurement"), m.state, progressCell(m), m.operator ?? "-", fmtDate(m.created_at)]),
  { id: "rig-measurements" });
}

export async function rigPage(root: HTMLElement, params: Params): Promise<Cleanup | void> {
  let rig: Rig;
  try {
    rig = await get<Rig>(`/rigs/${encodeURIComponent(params.id)}`);
  } catch (error) {
    root.append(link("/rigs", "All rigs"), notice("error", describe(error, "cannot load the rig")));
    return;
  }
  const status = h("div", { id: "rig-status" }, "asking the daemon...");
  const live = h("p", { id: "rig-live", class: "hint" });
  const progress = h("div", { id: "rig-calibration-state" });
  const calibrationsEl = h("div", {}, h("p", { class: "hint" }, "Loading..."));
  const recent = h("div", {}, h("p", { class: "hint" }, "Loading..."));
  const form = can("rig:control") ? startForm(rig) : null;
  const refreshStatus = async () => status.replaceChildren(statusView(await statusOf(rig.id)));
  const refreshRecords = async () => {
    try {
      const r = await records(rig.id);
      progress.replaceChildren(calibrationProgress(r) ?? "");
      calibrationsEl.replaceChildren(r.ended ? endedRunView(r.ended) : "", calibrationTable(r));
      recent.replaceChildren(recentMeasurements(r));
      if (form) drawStart(form, r);
    } catch (error) {
      calibrationsEl.replaceChildren(notice(error instanceof ApiError && error.unavailable ? "unavailable" : "error",
                                            describe(error, "cannot list calibrations and measurements")));
    }
  };
  const refresh = () => Promise.all([refreshStatus(), refreshRecords()]);
  root.append(h("p", {}, link("/rigs", "All rigs")), h("h1", { "data-title": `Rig ${rig.name}` }, rig.name),
    h("p", { class: "hint" }, `${rig.daemon_host}:${rig.daemon_port}${rig.simulated ? ", simulated" : ""}`),
    h("section", { class: "card" }, h("h2", {}, "Status and interlocks"), status, live), progress,
    h("h2", {}, "Calibrations"), calibrationsEl,
    form ? form.el : notice("info", "Starting a measurement needs the rig:control scope."),
    h("h2", {}, "Recent measurements"), recent);
  await refresh();
  let pending: ReturnType<typeof setTimeout> | null = null;
  const stream = subscribe([`rig:${rig.id}`], {
    onEvent: () => {  // a state change or progress: ask again, at most every second
      pending ??= setTimeout(() => {
        pending = null;
        void refresh();
      }, 1000);
    },
    onStatus: (s) => live.replaceChildren(s === "live" ? "following the rig live" : s),
  });
  const timer = setInterval(refresh, 4 * STATUS_POLL_MS);
  return () => {
    stream.close();
    clearInterval(timer);
    if (pending) clearTimeout(pending);
  };
}
