// A measurement's progress in two parts: the capture (steps on the rig), then the processing (its jobs).
//
// After the capture the measurement's `progress` is the processing's share (workers/pipeline.py PROGRESS), not
// steps; what a technician follows there is the jobs: the per-view jobs done of their total, and the stage now.

import type { Job, Measurement, MeasurementDetail } from "./api";
import { fmtPercent } from "./dom";

/** The pipeline's stages in words (workers/stages.py, workers/preview.py). */
const STAGES: Record<string, string> = {
  "pipeline.calibrate": "calibration", "pipeline.prepare": "preparing the views",
  "pipeline.view": "HDR and rectification per view", "pipeline.bundle": "the BTF bundle", "pipeline.fit": "the fit",
  "pipeline.difference": "the difference BTF", "pipeline.record": "recording the fitted model",
  "pipeline.compress": "compressing the flake BTF", "pipeline.preview": "the preview renders",
};
const VIEW = "pipeline.view";

export function stageName(kind: string): string {
  return STAGES[kind] ?? kind;
}

/** The capture is over (its steps are all on disk) once the measurement has a capture time. */
export function captured(m: Measurement): boolean {
  return m.captured_at !== null;
}

/** The capture's share done: all of it once captured, else the steps done of the planned. */
export function captureFraction(m: Measurement): number {
  return captured(m) ? 1 : m.progress;
}

function manifestSteps(m: MeasurementDetail): [number, number] | null {
  const done = m.manifest.steps_completed;
  const planned = m.manifest.steps_planned;
  return typeof done === "number" && typeof planned === "number" ? [done, planned] : null;
}

/** The capture in words; `live` what the page saw live ("12 steps and 480 frames seen live"), if anything. */
export function captureText(m: MeasurementDetail, live: string): string {
  const seen = live ? `; ${live}` : "";
  if (captured(m)) {
    const steps = manifestSteps(m);
    return `Capture complete${steps ? `: ${steps[0]} of ${steps[1]} steps` : ""}${seen}.`;
  }
  const ended = m.state === "failed" || m.state === "aborted";
  return `Capture${ended ? " stopped at" : ":"} ${Math.round(100 * m.progress)}% of the steps${seen}.`;
}

export interface Processing {
  /** The per-view jobs done and their total (null before the views fan out). */
  views: [number, number] | null;
  /** The stages running now (else queued), in words. */
  now: string[];
  text: string;
}

/** The processing in words from its jobs; null before the capture is complete. */
export function processing(m: MeasurementDetail): Processing | null {
  if (!captured(m)) return null;
  const views = m.jobs.filter((j) => j.kind === VIEW);
  const viewsDone = views.filter((j) => j.state === "succeeded").length;
  const active = (state: Job["state"]) => [...new Set(m.jobs.filter((j) => j.state === state).map((j) => j.kind))];
  const running = active("running");
  const now = (running.length ? running : active("queued")).map(stageName);
  const parts = [`${fmtPercent(m.progress, 0)} done`];
  if (views.length) parts.push(`${viewsDone} of ${views.length} per-view jobs done`);
  if (now.length) parts.push(`${running.length ? "now" : "next"}: ${now.join(", ")}`);
  else if (m.state === "processing") parts.push("waiting for the next stage");
  const jobsDone = m.jobs.filter((j) => j.state === "succeeded").length;
  parts.push(`${jobsDone} of ${m.jobs.length} jobs done`);
  return { views: views.length ? [viewsDone, views.length] : null, now,
           text: `Processing: ${parts.join("; ")}.` };
}

/** A list's progress cell: the capture's steps, or, once captured, the processing's share. */
export function progressCell(m: Measurement): string {
  return captured(m) ? `captured; ${fmtPercent(m.progress, 0)} processed`
                     : `${Math.round(100 * m.progress)}% of the steps`;
}
