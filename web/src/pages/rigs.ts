// Rigs: each one's state and interlocks (GET /api/v1/rigs, /rigs/{id}/status); a rig's page starts a measurement.

import {
  ApiError, type Calibration, type CalibrationPage, describe, get, type Material, type MaterialPage, type Measurement, type MeasurementPage,
  post, type Rig, type RigPage, type RigStatus,
} from "../api";
import { fmtDate, h, link, notice, table } from "../dom";
import { navigate, type Cleanup, type Params } from "../router";
import { can } from "../session";
import { subscribe } from "../sse";

const STATUS_POLL_MS = 5000;

/** The status cell of a rig: state, steps, interlocks; an unreachable daemon says so. */
export function statusView(status: RigStatus | ApiError): HTMLElement {
  if (status instanceof ApiError) {
    const text = status.unavailable ? "status not available on this server" : status.message;
    return h("span", { class: "rig-state state-unreachable", title: text },
      status.status === 503 || status.status === 504 ? "unreachable" : "unknown", h("small", {}, ` ${text}`));
  }
  return h("span", { class: `rig-state state-${status.state}` }, status.state,
    status.total ? h("small", {}, ` ${status.done ?? 0}/${status.total} steps`) : null,
    status.interlocks.length ? h("span", { class: "interlocks" },
      ...status.interlocks.map((i) => h("span", { class: "interlock" }, i))) : null,
    status.message ? h("small", {}, ` ${status.message}`) : null);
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
  root.append(table(["Rig", "Daemon", "State and interlocks"], rigs.map((rig) => {
    const cell = h("span", {}, "asking...");
    cells.set(rig.id, cell);
    return [link(`/rigs/${rig.id}`, rig.name, rig.simulated ? " (simulated)" : ""),
            `${rig.daemon_host}:${rig.daemon_port}`, cell];
  }), { id: "rig-table" }));
  const refresh = () => rigs.forEach(async (rig) => cells.get(rig.id)!.replaceChildren(statusView(
    await statusOf(rig.id))));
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

function startForm(rig: Rig): HTMLElement {
  const message = h("div", { id: "start-message" });
  const material = h("input", { id: "start-material", name: "material", required: true,
                                placeholder: "sample name (new or existing)" });
  const paintCode = h("input", { id: "start-paint-code", name: "paint_code", placeholder: "paint code (new only)" });
  const plan = h("select", { id: "start-plan", name: "plan" },
    ...["measurement", "led-board", "exposure-series"].map((p) => h("option", { value: p }, p)));
  const lights = h("input", { id: "start-lights", name: "lights", placeholder: "all, or e.g. 0,1,2" });
  const form = h("form", { id: "start-form", class: "card" }, h("h2", {}, "Start a measurement"),
    h("label", {}, "Sample", material), h("label", {}, "Paint code", paintCode), h("label", {}, "Plan", plan),
    h("label", {}, "Lights", lights), h("button", { type: "submit" }, "Start"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    const button = form.querySelector("button")!;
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
      button.disabled = false;
    }
  });
  return h("div", {}, form, message);
}

const CALIBRATION_KINDS = ["geometric", "radiometric"] as const;

/** The newest version of one kind: the list is by version, so the last item of the page of one (at most two
 * calls, however many versions the rig has). */
async function newestCalibration(rigId: number, kind: string): Promise<Calibration | undefined> {
  const path = `/rigs/${rigId}/calibrations`;
  const first = await get<CalibrationPage>(path, { kind, limit: 1 });
  if (first.total <= 1) return first.items[0];
  return (await get<CalibrationPage>(path, { kind, limit: 1, offset: first.total - 1 })).items[0];
}

/** The newest calibration of each kind (the one in force unless a later valid_from is still to come). */
async function calibrations(rigId: number): Promise<HTMLElement> {
  let latest: Calibration[];
  try {
    latest = (await Promise.all(CALIBRATION_KINDS.map((kind) => newestCalibration(rigId, kind))))
      .filter((c): c is Calibration => c !== undefined);
  } catch (error) {
    return notice(error instanceof ApiError && error.unavailable ? "unavailable" : "error",
                  describe(error, "cannot list calibrations"));
  }
  if (!latest.length) return notice("info", "No calibration yet: processing needs a geometric and a radiometric one.");
  return table(["Kind", "Version", "Valid from", "Cameras"], latest.map((c) => [c.kind,
    `v${c.version}`, fmtDate(c.valid_from), String(c.summary?.cameras ?? "-")]), { id: "rig-calibrations" });
}

async function recentMeasurements(rigId: number): Promise<HTMLElement> {
  try {
    const { items } = await get<MeasurementPage>("/measurements", { rig_id: rigId, limit: 10 });
    if (!items.length) return h("p", { class: "hint" }, "No measurement on this rig yet.");
    return table(["Measurement", "Material", "State", "Progress", "Operator", "Created"], items.map((m) => [
      link(`/measurements/${m.id}`, `#${m.id}`), link(`/materials/${m.material_id}`, `material ${m.material_id}`),
      m.state, `${Math.round(100 * m.progress)}%`, m.operator ?? "-", fmtDate(m.created_at)]),
    { id: "rig-measurements" });
  } catch (error) {
    return notice("error", describe(error, "cannot list measurements"));
  }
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
  const refresh = async () => status.replaceChildren(statusView(await statusOf(rig.id)));
  root.append(h("p", {}, link("/rigs", "All rigs")), h("h1", {}, rig.name),
    h("p", { class: "hint" }, `${rig.daemon_host}:${rig.daemon_port}${rig.simulated ? ", simulated" : ""}`),
    h("section", { class: "card" }, h("h2", {}, "Status and interlocks"), status, live),
    h("h2", {}, "Calibrations"), await calibrations(rig.id),
    can("rig:control") ? startForm(rig) : notice("info", "Starting a measurement needs the rig:control scope."),
    h("h2", {}, "Recent measurements"), await recentMeasurements(rig.id));
  await refresh();
  let pending: ReturnType<typeof setTimeout> | null = null;
  const stream = subscribe([`rig:${rig.id}`], {
    onEvent: () => {  // a state change or progress: ask again, at most every half second
      pending ??= setTimeout(() => {
        pending = null;
        void refresh();
      }, 500);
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
