// A material's measurements on its page: each linked, and the newest failed one explained with its jobs, so a
// material without a fitted model says why (rather than only "No fitted model yet").

import { get, type MeasurementDetail, type MeasurementPage } from "../api";
import { fmtDate, h, link, rich, table } from "../dom";
import { measurementFailure } from "../failures";
import { progressCell } from "../progress";

/** The section, filled once the measurements have loaded (the rest of the page does not wait for it). */
export function materialMeasurements(materialId: number): HTMLElement {
  const section = h("section", { id: "material-measurements" }, h("h2", {}, "Measurements"),
    h("p", { class: "hint" }, "Loading..."));
  void load(section, materialId).catch(() => section.replaceChildren(h("h2", {}, "Measurements"),
    h("p", { class: "hint" }, "The measurements cannot be listed on this server.")));
  return section;
}

async function load(section: HTMLElement, materialId: number): Promise<void> {
  const page = await get<MeasurementPage>("/measurements", { material_id: materialId, limit: 20 });
  const parts: HTMLElement[] = [h("h2", {}, "Measurements")];
  const failed = page.items.find((m) => m.state === "failed");
  if (failed) {
    const m = await get<MeasurementDetail>(`/measurements/${failed.id}`);
    const why = measurementFailure(m);
    const jobs = m.jobs.filter((j) => j.state === "failed");
    parts.push(h("div", { id: "material-failed-measurement", class: "notice error" },
      h("p", {}, "Measurement ", link(`/measurements/${m.id}`, `#${m.id}`), ` failed (${fmtDate(m.created_at)}). `,
        why ? rich(`${why.stage} ${why.cause}`) : ""),
      jobs.length ? h("p", {}, "Failed jobs: ", ...jobs.flatMap((j, i) =>
        [i ? ", " : "", link(`/jobs/${j.id}`, `#${j.id} ${j.kind}`)])) : null,
      why ? h("p", {}, h("strong", {}, "What to do next: "), rich(why.next)) : null));
  }
  parts.push(page.items.length ? table(["Measurement", "Rig", "State", "Progress", "Created", "Error"],
    page.items.map((m) => [link(`/measurements/${m.id}`, `#${m.id}`),
      m.rig_id ? link(`/rigs/${m.rig_id}`, m.rig_name ?? `rig #${m.rig_id}`) : "-", m.state, progressCell(m), fmtDate(m.created_at),
      rich(m.error ?? "")]),
    { id: "material-measurement-table" }) : h("p", { class: "hint" }, "No measurement of this material yet."));
  parts.push(h("p", {}, link(`/jobs?material_id=${materialId}`, "Every job of this material"),
    " (processing, refits, compression and previews)."));
  section.replaceChildren(...parts);
}
