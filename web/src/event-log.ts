// A measurement's events as sentences with their time, newest first, filterable by kind and by text.
//
// The events (server/events/routes.py) are the rig's (progress, fault, state, connection: relayed by the rig
// monitor), the measurement's own state changes (store/measurements.py) and its jobs' (workers/events.py); each
// carries `at`, when it was published, so a replayed line shows its own time.

import { fmtPercent, fmtTime, h, plural, rich } from "./dom";
import type { StreamEvent } from "./sse";

export type EventKind = "step" | "fault" | "state" | "job" | "rig";

/** The filter's choices: every kind, or one. */
const KINDS: [EventKind | "", string][] = [["", "every event"], ["step", "steps captured"], ["fault", "faults"],
  ["state", "state changes"], ["job", "processing jobs"], ["rig", "the rig's connection"]];

/** What the rig's engine says each state means. */
const RIG_STATES: Record<string, string> = {
  idle: "The rig is idle", running: "The rig is capturing", paused: "The rig paused at a step boundary",
  suspended: "The rig suspended the capture", complete: "The rig completed the capture",
  aborted: "The rig aborted the capture", failed: "The capture failed on the rig",
};
const JOB_STATES: Record<string, string> = {
  queued: "is queued", running: "is running", succeeded: "succeeded", failed: "failed", cancelled: "was cancelled",
};

function str(value: unknown): string {
  return value === null || value === undefined ? "" : String(value);
}

/** ": detail." or "." */
function tail(detail: unknown): string {
  const text = str(detail).trim();
  return text ? `: ${text.replace(/[.]$/, "")}.` : ".";
}

/** One event in words, and its kind. */
export function eventSentence(event: StreamEvent): { kind: EventKind; text: string } {
  const d = event.data;
  if (event.type === "job") {
    const progress = d.state === "running" && typeof d.progress === "number"
      ? `, ${fmtPercent(d.progress, 0)} done` : "";
    return { kind: "job", text: `Job #${str(d.job_id)} (${str(d.kind)}) ${JOB_STATES[str(d.state)] ?? str(d.state)}` +
                                `${progress}${tail(d.message)}` };
  }
  const what = str(d.event);
  const step = str(d.key ?? d.step);
  if (what === "progress") {
    const at = d.loop !== undefined && d.light !== undefined ? ` (loop ${str(d.loop)}, light ${str(d.light)})` : "";
    const count = typeof d.done === "number" && typeof d.total === "number"
      ? `; ${d.done} of ${d.total} steps done` : "";
    const frames = typeof d.frames === "number" ? plural(d.frames, "frame") : "its frames";
    return { kind: "step", text: `Step ${step}${at} captured: ${frames}${count}.` };
  }
  if (what === "fault") return { kind: "fault", text: `Fault at step ${step}${tail(d.problem)}` };
  if (what === "connection") {
    return { kind: "rig", text: d.state === "unreachable" ? `The rig daemon is unreachable${tail(d.message)}`
                                                          : `The rig daemon is ${str(d.state)}${tail(d.message)}` };
  }
  if (what === "state") {
    const said = RIG_STATES[str(d.state)] ?? `The rig is ${str(d.state)}`;
    return { kind: "state", text: `${said}${tail(str(d.reason) || str(d.message))}` };
  }
  if (event.type === "measurement" && d.state !== undefined) {  // the measurement's own state (store/measurements.py)
    const stage = str(d.stage) && str(d.stage) !== str(d.state) ? ` (stage ${str(d.stage)})` : "";
    return { kind: "state", text: `The measurement is ${str(d.state)}${stage}${tail(d.error)}` };
  }
  const fields = Object.entries(d).filter(([k]) => !["channel", "at", "measurement_id", "event"].includes(k))
    .map(([k, v]) => `${k} ${typeof v === "object" ? JSON.stringify(v) : str(v)}`);
  return { kind: "state", text: `${what || event.type}${tail(fields.join(", "))}` };
}

/** One event as a list item: its time, then its sentence (its kind in data-kind). */
export function eventLine(event: StreamEvent): HTMLLIElement {
  const { kind, text } = eventSentence(event);
  const at = str(event.data.at);
  return h("li", { "data-kind": kind, class: `log-${kind}` }, h("time", { datetime: at }, fmtTime(at)), " ",
           rich(text));
}

/** The log: newest first, at most `max` lines, with a kind filter and a text search. */
export class EventLog {
  readonly list = h("ol", { id: "measurement-log", class: "log" });
  private readonly kind = h("select", { id: "log-kind", name: "kind" },
    ...KINDS.map(([value, label]) => h("option", { value }, label)));
  private readonly search = h("input", { id: "log-search", name: "search", type: "search",
                                         placeholder: "words in the line" });
  readonly el = h("section", { id: "events" },
    h("div", { class: "filters" }, h("label", {}, "Show ", this.kind), h("label", {}, "Find ", this.search)),
    this.list);

  constructor(private readonly max = 200) {
    this.kind.addEventListener("change", () => this.filter());
    this.search.addEventListener("input", () => this.filter());
  }

  add(event: StreamEvent): void {
    const line = eventLine(event);
    line.hidden = !this.shows(line);
    this.list.prepend(line);
    while (this.list.children.length > this.max) this.list.lastElementChild!.remove();
  }

  private shows(line: HTMLElement): boolean {
    const words = this.search.value.trim().toLowerCase();
    return (!this.kind.value || line.dataset.kind === this.kind.value) &&
      (!words || (line.textContent ?? "").toLowerCase().includes(words));
  }

  private filter(): void {
    for (const line of this.list.children) (line as HTMLElement).hidden = !this.shows(line as HTMLElement);
  }
}
