// Jobs: the list with failures first to hand, a job's log and error, retry and cancel (GET/POST /api/v1/jobs).

import { ApiError, describe, get, type Job, type JobDetail, type JobPage, post } from "../api";
import { append, fill, fmtDate, h, link, notice, rich, table } from "../dom";
import { attemptsText, jobFailure } from "../failures";
import type { Cleanup, Params } from "../router";
import { can } from "../session";
import { subscribe } from "../sse";

const STATES = ["", "failed", "running", "queued", "succeeded", "cancelled"];
const RETRYABLE = new Set(["failed", "cancelled"]);
const CANCELLABLE = new Set(["queued", "running"]);
/** The owners a list of jobs can be narrowed to: query name, page, and what it is called. */
const OWNERS: [string, string, string][] = [["measurement_id", "/measurements", "measurement"],
                                            ["material_id", "/materials", "material"]];

function action(job: Job, verb: "retry" | "cancel", done: (job: JobDetail) => void, out: HTMLElement):
    HTMLButtonElement {
  const button = h("button", { type: "button", class: `job-${verb}`, "data-job": job.id }, verb);
  button.addEventListener("click", async () => {
    button.disabled = true;
    try {
      done(await post<JobDetail>(`/jobs/${job.id}/${verb}`));
    } catch (error) {
      out.replaceChildren(notice("error", describe(error, `${verb} of job ${job.id} failed`)));
      button.disabled = false;
    }
  });
  return button;
}

function actions(job: Job, done: (job: JobDetail) => void, out: HTMLElement): HTMLElement {
  if (!can("jobs:run")) return h("span", {});
  // a deterministic failure (a fit refused for its data) fails the same way again: no retry
  const retry = RETRYABLE.has(job.state) && !jobFailure(job)?.deterministic;
  return h("span", { class: "buttons" }, retry ? action(job, "retry", done, out) : null,
    CANCELLABLE.has(job.state) ? action(job, "cancel", done, out) : null);
}

export async function jobsPage(root: HTMLElement, _params: Params, query: URLSearchParams): Promise<Cleanup | void> {
  let state = query.get("state") ?? "";
  let loads = 0;
  const filter = h("select", { id: "job-state", name: "state" },
    ...STATES.map((s) => h("option", { value: s, selected: s === state }, s || "every state")));
  // Filtered in place (the address replaced, not a new page): the select keeps the keyboard's focus, and its
  // arrow keys, which change it at each press, step through the states.
  // the jobs of one measurement or material (their pages link here), kept with the state filter
  const owner = OWNERS.map(([name, path, what]) => ({ name, path, what, id: Number(query.get(name)) || null }))
    .find((o) => o.id !== null);
  const address = () => {
    const next = new URLSearchParams();
    if (owner) next.set(owner.name, String(owner.id));
    if (state) next.set("state", state);
    return next.size ? `/jobs?${next}` : "/jobs";
  };
  filter.addEventListener("change", () => {
    state = filter.value;
    history.replaceState(null, "", address());
    void load();
  });
  const message = h("div", {});
  const list = h("div", { id: "job-list" }, h("p", { class: "hint" }, "Loading..."));
  append(root, h("h1", {}, owner ? `Jobs of ${owner.what} #${owner.id}` : "Jobs"),
    owner ? h("p", { id: "job-owner" }, link(`${owner.path}/${owner.id}`, `The ${owner.what}`), "; ",
              link(state ? `/jobs?state=${state}` : "/jobs", "every job")) : null,
    h("p", {}, h("label", {}, "Show ", filter)), message, list);

  async function load(): Promise<boolean> {
    const ticket = ++loads;
    let page: JobPage;
    try {
      page = await get<JobPage>("/jobs", { state, limit: 100, ...(owner ? { [owner.name]: owner.id } : {}) });
      if (ticket !== loads) return true;  // a later filter's answer draws the list
    } catch (error) {
      list.replaceChildren(notice(error instanceof ApiError && error.unavailable ? "unavailable" : "error",
                                  describe(error, "cannot list jobs")));
      return false;
    }
    list.replaceChildren(page.items.length ? table(
      ["Job", "Stage", "State", "Progress", "Attempts", "Measurement", "Material", "Error", "Created", ""],
      page.items.map((j) => [link(`/jobs/${j.id}`, `#${j.id}`), j.kind,
        h("span", { class: `job-state state-${j.state}` }, j.state), `${Math.round(100 * j.progress)}%`,
        attemptsText(j), j.measurement_id ? link(`/measurements/${j.measurement_id}`,
          `#${j.measurement_id}`) : "-", j.material_id ? link(`/materials/${j.material_id}`, `#${j.material_id}`) : "-",
        h("span", { class: "error-text" }, rich(j.error ?? "")), fmtDate(j.created_at),
        actions(j, () => void load(), message)]), { id: "job-table" })
      : notice("info", state ? `No ${state} job.` : "No job yet."));
    return true;
  }

  if (!(await load())) return;
  let pending: ReturnType<typeof setTimeout> | null = null;
  const stream = subscribe(["jobs"], { onEvent: () => {
    pending ??= setTimeout(() => {
      pending = null;
      void load();
    }, 700);
  } });
  return () => {
    stream.close();
    if (pending) clearTimeout(pending);
  };
}

/** The calibrations a pipeline.calibrate job used or computed (its result), on their rig's page. */
function calibrationsOf(job: JobDetail): HTMLElement[] {
  const rig = job.payload.rig_id;
  const found = (job.result?.calibrations ?? {}) as Record<string, { calibration_id?: number | null;
    version?: number | null }>;
  return Object.entries(found).filter(([, c]) => c.calibration_id && typeof rig === "number").map(([kind, c]) =>
    link(`/rigs/${rig}#calibration-${c.calibration_id}`, `${kind} v${c.version ?? "?"}`));
}

/** What the job belongs to: its measurement, material, rig and calibrations, each linked. */
function related(job: JobDetail): HTMLElement {
  const rig = job.payload.rig_id;
  const parts: [string, HTMLElement[]][] = [
    ["Measurement", job.measurement_id ? [link(`/measurements/${job.measurement_id}`, `#${job.measurement_id}`)] : []],
    ["Material", job.material_id ? [link(`/materials/${job.material_id}`, `#${job.material_id}`)] : []],
    ["Rig", typeof rig === "number" ? [link(`/rigs/${rig}`, `#${rig}`)] : []],
    ["Calibration", calibrationsOf(job)],
    ["Fanned out by", job.parent_id ? [link(`/jobs/${job.parent_id}`, `job #${job.parent_id}`)] : []],
  ];
  return h("p", { id: "job-related" }, ...parts.filter(([, links]) => links.length).flatMap(([name, links], i) =>
    [i ? "; " : "", `${name} `, ...links.flatMap((a, j) => [j ? ", " : "", a])]));
}

export async function jobPage(root: HTMLElement, params: Params): Promise<void> {
  const message = h("div", {});
  const body = h("div", {});
  root.append(h("p", {}, link("/jobs", "All jobs")), message, body);

  async function show(job?: JobDetail): Promise<void> {
    try {
      job ??= await get<JobDetail>(`/jobs/${encodeURIComponent(params.id)}`);
    } catch (error) {
      body.replaceChildren(notice("error", describe(error, "cannot load the job")));
      return;
    }
    const failure = jobFailure(job);
    const attempts = attemptsText(job) ? `, attempt ${job.attempts} of ${job.max_attempts}` : "";
    fill(body, h("h1", {}, `Job #${job.id}: ${job.kind}`),
      h("p", { id: "job-status", class: `status state-${job.state}` }, job.state,
        ` - ${Math.round(100 * job.progress)}%${attempts}`),
      job.error ? notice("error", job.error) : null,
      failure ? h("div", { id: "job-failure", class: "card" }, h("p", { id: "job-failure-why" }, rich(failure.why)),
        h("p", { id: "job-failure-next" }, h("strong", {}, "What to do next: "), rich(failure.next))) : null,
      related(job),
      actions(job, (j) => void show(j), message),
      h("dl", {}, ...([["Worker", job.worker ?? "-"], ["Created", fmtDate(job.created_at)],
        ["Started", fmtDate(job.started_at)], ["Finished", fmtDate(job.finished_at)],
        ["Timeout", `${job.timeout_s} s`]] as [string, string][]).flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)])),
      h("h2", {}, "Log"), h("pre", { id: "job-log", class: "log" }, job.log || "(empty)"),
      h("h2", {}, "Inputs"), h("pre", {}, JSON.stringify(job.payload, null, 1)),
      job.result ? h("h2", {}, "Result") : null, job.result ? h("pre", {}, JSON.stringify(job.result, null, 1)) : null);
  }

  await show();
}
