// Failures in words a technician understands: why a job or a measurement failed, and what to do next.
//
// A fit refused for its data (workers/stages.py raises "the fit failed (STATUS): message", STATUS one of
// carpaint/fit/staged.py's) fails the same way on every retry: no Retry, but what can change the outcome.

import type { Job, Measurement, MeasurementDetail } from "./api";

/** Why a fit was refused, by its status, and what changes the outcome (a retry of the same data does not). */
const FIT_REFUSALS: Record<string, { why: string; next: string }> = {
  "no-data": { why: "the images had no usable pixels of the sample",
               next: "check that the sample sits in the rig's field of view and re-capture it" },
  black: { why: "the images were black: too little light reached the cameras",
           next: "check the lights and the exposure, then re-capture the sample" },
  saturated: { why: "the images were over-exposed (clipped)",
               next: "lower the exposure or the light's power, then re-capture the sample" },
  noise: { why: "the measured light does not depend on direction: noise or a wrong rig geometry, not a paint",
           next: "check the rig's geometric calibration and that the sample is flat and clean, then re-capture it" },
  "poor-fit": { why: "the paint model does not explain the measured data",
                next: "re-capture the sample (check for over-exposure and the calibration), or re-fit with other " +
                      "fit options (lobes, method, colour table)" },
};
const FIT_REFUSED = /^the fit failed \(([a-z-]+)\)/;

/** A message as the end of a sentence: one full stop. */
function sentence(text: string): string {
  return /[.!?]$/.test(text) ? text : `${text}.`;
}

export interface JobFailure {
  /** True when running the job again on the same inputs fails the same way. */
  deterministic: boolean;
  why: string;
  next: string;
}

/** A failed job in words; null for a job that did not fail. */
export function jobFailure(job: Job): JobFailure | null {
  if (job.state !== "failed") return null;
  const refusal = FIT_REFUSALS[FIT_REFUSED.exec(job.error ?? "")?.[1] ?? ""];
  if (refusal) return { deterministic: true, why: `The fit was refused: ${refusal.why}.`,
                        next: `A retry fails the same way; ${refusal.next}.` };
  return { deterministic: false, why: job.error ? `It stopped with: ${sentence(job.error)}` : "It stopped without a message.",
           next: "Retry it: a passing problem (a worker stopped, a full disk since cleared) does not come back; if it " +
                 "fails again, call whoever looks after the lab's server with the job's log." };
}

/** Attempts are news only when there was more than one, or the job failed. */
export function attemptsText(job: Job): string {
  return job.attempts > 1 || job.state === "failed" ? `${job.attempts}/${job.max_attempts}` : "";
}

/** A capture that failed on the rig (not in processing) continues from its journal (docs/api.md). */
export function resumable(m: Measurement): boolean {
  return m.state === "failed" && !m.captured_at;
}

export interface MeasurementFailure {
  stage: string;
  cause: string;
  next: string;
}

/** A failed measurement in words: where it stopped, why, and what to do next. */
export function measurementFailure(m: MeasurementDetail): MeasurementFailure | null {
  if (m.state !== "failed") return null;
  const error = m.error ?? "no message was recorded";
  if (resumable(m)) {
    return { stage: `The capture stopped on the rig at ${Math.round(100 * m.progress)}% of its steps.`,
             cause: `The rig said: ${sentence(error)}`,
             next: "Resume: the rig continues at the first step it has not captured; nothing captured is lost. " +
                   "Check the rig (power, cables, the door) first; if it stops again, call the rig's maintainer." };
  }
  const job = m.jobs.find((j) => j.state === "failed");
  const failure = job ? jobFailure(job) : null;
  if (job && failure) {
    return { stage: `The capture completed; processing failed in the ${job.kind} job (#${job.id}).`,
             cause: failure.why,
             next: failure.deterministic ? `${failure.next} Re-run measures the sample again.`
                                         : `${failure.next} Or Re-run to measure the sample again.` };
  }
  return { stage: "The capture completed; processing failed.", cause: `The server said: ${sentence(error)}`,
           next: "Re-run to measure the sample again; if it fails the same way, call whoever looks after the lab's " +
                 "server." };
}
