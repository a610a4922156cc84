// One calibration version (GET /api/v1/calibrations/{id}): its figures, its rig, what computed it, and the
// measurements whose processing used it (GET /api/v1/measurements?calibration_id=, paged).

import { ApiError, type Calibration, describe, get, type MeasurementPage, type Rig } from "../api";
import { fmtDate, h, link, notice, table } from "../dom";
import { progressCell } from "../progress";
import type { Params } from "../router";

const PAGE_SIZE = 20;

/** "3 measurements" (linked to the calibration's page), or "none yet": who used the calibration. */
export async function usedByCell(c: Calibration): Promise<HTMLElement> {
  const page = await get<MeasurementPage>("/measurements", { calibration_id: c.id, limit: 1 });
  if (!page.total) return h("span", { class: "hint" }, "none yet");
  return link(`/calibrations/${c.id}`, `${page.total} measurement${page.total === 1 ? "" : "s"}`);
}

function figure(value: unknown): string {
  if (value === null || value === undefined) return "-";
  if (Array.isArray(value)) return value.length ? value.join(", ") : "none";
  return String(value);
}

async function usedBy(section: HTMLElement, c: Calibration, offset: number): Promise<void> {
  const page = await get<MeasurementPage>("/measurements", { calibration_id: c.id, limit: PAGE_SIZE, offset });
  if (!page.total) {
    section.replaceChildren(h("h2", {}, "Measurements that used it"),
      h("p", { class: "hint" }, "No measurement's processing has used this calibration yet."));
    return;
  }
  const pager = (label: string, to: number) => link(`/calibrations/${c.id}?offset=${to}`, label);
  section.replaceChildren(h("h2", {}, "Measurements that used it"),
    h("p", { id: "calibration-used-count", class: "hint" }, `${page.total} measurement${page.total === 1 ? "" : "s"}`
      + `; showing ${offset + 1}-${offset + page.items.length}, newest first`),
    table(["Measurement", "Material", "Plan", "State", "Progress", "Created"], page.items.map((m) => [
      link(`/measurements/${m.id}`, `#${m.id}`), link(`/materials/${m.material_id}`, m.material_name),
      String(m.plan.name ?? "measurement"), m.state, progressCell(m), fmtDate(m.created_at)]),
    { id: "calibration-measurements" }),
    h("nav", { class: "pager" },
      offset > 0 ? pager("Previous", Math.max(0, offset - PAGE_SIZE)) : null,
      offset + page.items.length < page.total ? pager("Next", offset + PAGE_SIZE) : null));
}

export async function calibrationPage(root: HTMLElement, params: Params, query: URLSearchParams): Promise<void> {
  let c: Calibration;
  try {
    c = await get<Calibration>(`/calibrations/${encodeURIComponent(params.id)}`);
  } catch (error) {
    root.append(link("/rigs", "All rigs"), notice("error", describe(error, "cannot load the calibration")));
    return;
  }
  const rig = await get<Rig>(`/rigs/${c.rig_id}`).catch(() => null);
  const rigName = rig?.name ?? `rig #${c.rig_id}`;
  const offset = Math.max(0, Number(query.get("offset")) || 0);
  const used = h("section", { id: "calibration-used" }, h("h2", {}, "Measurements that used it"),
    h("p", { class: "hint" }, "Loading..."));
  const { format: _format, version: _version, ...figures } = c.summary ?? {};
  root.append(h("p", {}, link(`/rigs/${c.rig_id}#calibration-${c.id}`, `All calibrations of ${rigName}`)),
    h("h1", { "data-title": `Calibration ${c.kind} v${c.version} of ${rigName}` },
      `${c.kind[0].toUpperCase()}${c.kind.slice(1)} calibration v${c.version}`),
    h("p", { id: "calibration-links" }, "Of rig ", link(`/rigs/${c.rig_id}`, rigName), ", in force from ",
      fmtDate(c.valid_from), ", ", c.job_id ? h("span", {}, "computed by ", link(`/jobs/${c.job_id}`, `job #${c.job_id}`))
        : "uploaded", ` ${fmtDate(c.created_at)}.`),
    table(["Figure", "Value"], Object.entries(figures).map(([name, value]) => [name.replaceAll("_", " "), figure(value)]),
      { id: "calibration-summary" }),
    h("p", { class: "hint" }, `SHA-256 ${c.sha256}`), used);
  await usedBy(used, c, offset).catch((error) => used.replaceChildren(h("h2", {}, "Measurements that used it"),
    notice(error instanceof ApiError && error.unavailable ? "unavailable" : "error",
           describe(error, "cannot list the measurements that used it"))));
}
