// A material: its fields, the fitted model's quality report, preview renders and diagnostics plots, its compressed
// flake BTF, versions and artifacts.

import { type Artifact, authHeaders, del, describe, type FittedModel, get, type MaterialDetail, type MaterialPage,
  type Variant, type VariantPage, type VariantSummary } from "../api";
import { fmtBytes, fmtDate, fmtNumber, fmtPercent, h, link, notice, rich, table } from "../dom";
import { diagnosticPlots } from "../plots/diagnostics";
import { type ColourTable, type Fit, fitOf } from "../plots/model";
import { colourTriangle } from "../plots/triangle";
import { navigate, type Params } from "../router";
import { can } from "../session";
import { materialMeasurements } from "./material-measurements";

function definitions(entries: [string, Node | string][]): HTMLDListElement {
  return h("dl", {}, ...entries.flatMap(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]));
}

function errors(values: Record<string, number | null> | undefined): string {
  if (!values || !Object.keys(values).length) return "-";
  return Object.entries(values).map(([k, v]) => `${k}: ${fmtPercent(v, 2)}`).join(", ");
}

/** The quality report: did the fit succeed, how well does it explain the data, what should a technician know. */
export function qualityReport(fit: Fit, model: FittedModel): HTMLElement {
  const ok = fit.success !== false;
  const extra = Object.entries(model.diagnostics).filter(([k, v]) =>
    !(k in fit) && (typeof v === "number" || typeof v === "string" || typeof v === "boolean"));
  return h("section", { id: "quality", class: "card" },
    h("h2", {}, "Quality report"),
    h("p", { id: "quality-status", class: ok ? "status ok" : "status failed" },
      ok ? "Fit succeeded" : "Fit FAILED", fit.status ? ` (${fit.status})` : "",
      fit.message ? rich(`: ${fit.message}`) : ""),
    fit.warnings?.length ? h("ul", { id: "quality-warnings", class: "warnings" },
      ...fit.warnings.map((w) => h("li", {}, rich(w)))) : h("p", { class: "hint" }, "No warnings."),
    definitions([
      ["Lobes (K)", String(fit.lobe_count ?? fit.brdf?.lobes.length ?? "-")],
      ["Held-out error per K", errors(fit.lobe_errors)],
      ["Training residuals", errors(fit.residuals)],
      ["Colour table", `${fit.colour_table?.kind ?? "-"}; held-out colour error ${errors(fit.colour_errors)}`],
      ["Samples", fit.sample_counts ? Object.entries(fit.sample_counts).map(([k, v]) => `${k}: ${v}`).join(", ") : "-"],
      ["Optimiser", `${fit.method ?? "-"}, ${fit.iterations ?? "-"} iterations`],
      ["Pipeline", `${model.pipeline_version}${model.provenance.producer ? ` (${model.provenance.producer})` : ""}`],
      ...extra.map(([k, v]): [string, string] => [k, typeof v === "number" ? fmtNumber(v, 4) : String(v)]),
    ]),
    fit.brdf ? table(["Lobe", "ks", "m", "F0"], fit.brdf.lobes.map((l, i) =>
      [String(i + 1), fmtNumber(l.ks, 4), fmtNumber(l.m, 4), fmtNumber(l.F0, 4)]), { id: "lobe-table" }) : null,
    fit.brdf ? h("p", { class: "hint" }, `kd = ${fmtNumber(fit.brdf.kd, 4)}`) : null);
}

/** An artifact's bytes fetched with the credential (a plain link or img cannot carry a pasted key). */
export async function fetchArtifact(artifact: Artifact): Promise<Blob> {
  const response = await fetch(artifact.download_url, { headers: authHeaders(), credentials: "same-origin" });
  if (!response.ok) throw new Error(`download failed: ${response.status}`);
  return response.blob();
}

/** Download with the credential. */
async function download(artifact: Artifact): Promise<void> {
  const href = URL.createObjectURL(await fetchArtifact(artifact));
  const a = h("a", { href, download: artifact.filename });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(href), 10_000);
}

export function downloadButton(artifact: Artifact): HTMLButtonElement {
  const button = h("button", { type: "button" }, "Download");
  button.addEventListener("click", () => void download(artifact).catch((e) => button.replaceWith(
    notice("error", (e as Error).message))));
  return button;
}

function artifactList(artifacts: Artifact[]): HTMLElement {
  if (!artifacts.length) return h("p", { class: "hint" }, "No artifacts.");
  return table(["Kind", "File", "Version", "Size", "Created", ""], artifacts.map((a) =>
    [a.kind, a.filename, a.model_version ? `v${a.model_version}` : "-", fmtBytes(a.size_bytes),
     fmtDate(a.created_at), downloadButton(a)]), { id: "artifact-table" });
}

/** The budget a compression was asked to meet, in words. */
function fmtBudget(budget: unknown): string {
  if (!budget || typeof budget !== "object") return "-";
  const b = budget as Record<string, number>;
  if (b.relative_rms !== undefined) return `RMS error at most ${fmtPercent(b.relative_rms)} of the BTF's`;
  if (b.rms !== undefined) return `RMS error at most ${fmtNumber(b.rms)} 1/sr`;
  if (b.size_bytes !== undefined) return `at most ${fmtBytes(b.size_bytes)} with MIP levels`;
  if (b.components !== undefined) return `${b.components} components per view group`;
  return JSON.stringify(budget);
}

/** A version's preview renders (pipeline.preview: a sphere under each environment map), the newest per environment
 * (a retried compression renders again), in the order they were made. */
export function previewRenders(artifacts: Artifact[], version: number): Artifact[] {
  const latest = new Map<string, Artifact>();
  for (const a of artifacts) {
    if (a.kind === "render" && a.model_version === version && a.metadata?.preview === true) {
      const environment = String(a.metadata.environment);
      if ((latest.get(environment)?.id ?? -1) < a.id) latest.set(environment, a);
    }
  }
  return [...latest.values()].sort((a, b) => a.id - b.id);
}

/** A preview's image, fetched with the credential. */
export function previewImage(artifact: Artifact, size = 256): HTMLImageElement {
  const m = artifact.metadata ?? {};
  const img = h("img", { alt: `${m.scene ?? "preview"} under ${m.environment ?? "?"}`, width: size, height: size,
                         "data-environment": String(m.environment ?? "") });
  void fetchArtifact(artifact).then((blob) => { img.src = URL.createObjectURL(blob); })
    .catch((e) => img.replaceWith(notice("error", (e as Error).message)));
  return img;
}

/** The preview renders of the shown version. */
function previews(artifacts: Artifact[], model: FittedModel): HTMLElement {
  const renders = previewRenders(artifacts, model.version);
  const section = h("section", { id: "previews", class: "card" }, h("h2", {}, "Preview"));
  if (!renders.length) {
    section.append(h("p", { class: "hint" }, "No preview of this version yet: the pipeline renders one after "
      + "the fit (the pipeline.preview job; see the measurement's jobs)."));
    return section;
  }
  const figures = renders.map((a) => {
    const m = a.metadata ?? {};
    const img = previewImage(a);
    const size = Array.isArray(m.size) ? m.size.join(" x ") : "-";
    return h("figure", {}, img, h("figcaption", {}, `${m.environment ?? "?"}: ${m.scene ?? "-"}, ${size} px, `
      + `${m.spp ?? "-"} spp, ${m.flakes ? "with" : "without"} flakes `, downloadButton(a)));
  });
  section.append(h("div", { class: "preview-images" }, ...figures));
  return section;
}

/** The compressed flake BTF of the shown version: its size and the budget it met. */
function compressedFlakes(artifacts: Artifact[], model: FittedModel): HTMLElement | null {
  const rows = artifacts.filter((a) => a.kind === "compressed-btf" && a.model_version === model.version);
  if (!rows.length) return null;
  return h("section", { id: "compressed-btf", class: "card" }, h("h2", {}, "Compressed flake BTF"),
    table(["File", "Stored", "Factors", "Budget", "Error met", "Components", "Scheme", ""], rows.map((a) => {
      const m = a.metadata ?? {};
      return [a.filename, fmtBytes(a.size_bytes), fmtBytes(m.model_bytes), fmtBudget(m.budget),
              `${fmtPercent(m.relative_rms, 2)} relative RMS`, String(m.components ?? "-"),
              `${m.layout ?? "-"}, groups of ${m.group_size ?? "-"}`, downloadButton(a)];
    }), { id: "compressed-table" }));
}

/** Pick what to compare the shown version with: another version of this material, or another material's newest. */
function comparePicker(material: MaterialDetail, model: FittedModel): HTMLElement {
  const select = h("select", { id: "compare-with", name: "with" },
    h("optgroup", { label: "Versions of this material" }, ...material.versions.filter((v) => v.version !== model.version)
      .map((v) => h("option", { value: `${material.id}:${v.version}` }, `v${v.version}, fitted ${fmtDate(v.created_at)}`))));
  const button = h("button", { type: "submit" }, "Compare");
  const form = h("form", { id: "compare-form", class: "filters" },
    h("label", { for: "compare-with" }, `Compare v${model.version} with `), select, button);
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    if (select.value) navigate(`/compare?a=${material.id}:${model.version}&b=${select.value}`);
  });
  void get<MaterialPage>("/materials", { limit: 200 }).then((page) => {
    const others = page.items.filter((m) => m.id !== material.id && m.latest_version !== null);
    if (others.length) {
      select.append(h("optgroup", { label: "Other materials (their newest version)" }, ...others.map((m) =>
        h("option", { value: `${m.id}:${m.latest_version}` }, `${m.name}, v${m.latest_version}`))));
    }
  }).catch(() => { /* the versions alone can still be compared */ });
  return h("section", { id: "compare", class: "card" }, h("h2", {}, "Compare"), form,
    h("p", { class: "hint" }, "Side by side: parameters, held-out errors, the model curves overlaid, the colour "
      + "tables on one triangle and the previews."));
}

/** The material's variants (designers' edits, newest first): open one in the colour editor, delete one. */
function variantList(material: MaterialDetail, model: FittedModel): HTMLElement {
  const body = h("div", { id: "variant-list" }, h("p", { class: "hint" }, "Loading variants..."));
  const section = h("section", { id: "variants", class: "card" }, h("h2", {}, "Variants"),
    h("p", {}, link(`/materials/${material.id}/edit?version=${model.version}`, `Open v${model.version} in the colour `
      + "editor"), h("span", { class: "hint" }, " (recolour on the colour triangle, take another paint's flakes, "
      + "save as a variant)")), body);
  const load = () => get<VariantPage>(`/materials/${material.id}/variants`, { limit: 100 }).then((page) => {
    if (!page.items.length) {
      body.replaceChildren(h("p", { class: "hint" }, "No variants yet."));
      return;
    }
    body.replaceChildren(table(["Name", "Edits", "Flakes from", "Delta E 2000 (15 / 45 / 110)", "By", "Saved", ""],
      page.items.map((v) => {
        const remove = can("variants:write") ? h("button", { type: "button", class: "delete-variant",
                                                             "data-variant": v.id }, "Delete") : null;
        remove?.addEventListener("click", () => {
          if (!confirm(`Delete the variant "${v.name}"? The fitted model is not changed.`)) return;
          void del(`/variants/${v.id}`).then(load).catch((e) => remove.replaceWith(
            notice("error", describe(e, "cannot delete"))));
        });
        return [v.name, `v${v.fitted_model_version}`,
          v.flakes_from ? link(`/materials/${v.flakes_from.material_id}`, `material ${v.flakes_from.material_id} `
            + `v${v.flakes_from.version}`) : "-",
          v.delta_e ? v.delta_e.map((d) => fmtNumber(d.delta_e_2000, 3)).join(" / ") : "-",
          v.created_by ?? "-", fmtDate(v.created_at),
          h("span", { class: "buttons" }, link(`/materials/${material.id}/edit?variant=${v.id}`, "Open"), remove)];
      }), { id: "variant-table" }));
    if (page.items.length) body.append(variantCompare(model, page.items));
  }).catch((error) => body.replaceChildren(notice("error", describe(error, "cannot list variants"))));
  void load();
  return section;
}

/** Two of the variants (or one and the fitted model) side by side: their colour tables on one triangle, their
 * Delta E 2000 to the fitted model at aspecular 15, 45 and 110 degrees. */
function variantCompare(model: FittedModel, items: VariantSummary[]): HTMLElement {
  const options = () => [h("option", { value: "" }, `the fitted model (v${model.version})`),
    ...items.map((v) => h("option", { value: String(v.id) }, `${v.name} (variant ${v.id})`))];
  const a = h("select", { id: "variant-a", "aria-label": "first" }, ...options());
  const b = h("select", { id: "variant-b", "aria-label": "second" }, ...options());
  a.value = String(items[0].id);
  const out = h("div", { id: "variant-comparison" });
  const form = h("form", { id: "variant-compare-form", class: "filters" }, "Compare ", a, " with ", b,
    h("button", { type: "submit" }, "Compare"));
  const fitted = fitOf(model.parameters, model.diagnostics).colour_table;
  const side = async (id: string): Promise<{ name: string; table: ColourTable | null | undefined;
                                              delta: string[] }> => {
    if (!id) return { name: `fitted v${model.version}`, table: fitted, delta: ["0", "0", "0"] };
    const v = await get<Variant>(`/variants/${id}`);
    return { name: v.name, table: v.result?.colour_table ?? (v.edit.colour_table ?? fitted),
             delta: (v.result?.delta_e ?? []).map((d) => fmtNumber(d.delta_e_2000, 3)) };
  };
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    out.replaceChildren(h("p", { class: "hint" }, "Loading..."));
    void Promise.all([side(a.value), side(b.value)]).then(([x, y]) => {
      const series = [x, y].filter((s) => s.table).map((s) => ({ name: s.name, table: s.table as ColourTable }));
      out.replaceChildren(
        table(["", x.name, y.name], ["15", "45", "110"].map((angle, i) =>
          [`Delta E 2000 at ${angle} deg`, x.delta[i] ?? "-", y.delta[i] ?? "-"]), { id: "variant-compare-table" }),
        colourTriangle(series, { id: "plot-variant-triangle", title: "Both colour tables (circles, squares)" }));
    }).catch((error) => out.replaceChildren(notice("error", describe(error, "cannot compare"))));
  });
  return h("div", { class: "variant-compare" }, form, out);
}

export async function materialPage(root: HTMLElement, params: Params, query: URLSearchParams): Promise<void> {
  root.append(h("p", { class: "hint" }, "Loading..."));
  let material: MaterialDetail;
  let model: FittedModel | null;
  try {
    material = await get<MaterialDetail>(`/materials/${encodeURIComponent(params.id)}`);
    const wanted = Number(query.get("version"));
    model = wanted && wanted !== material.latest_model?.version
      ? await get<FittedModel>(`/materials/${material.id}/models/${wanted}`) : material.latest_model;
  } catch (error) {
    root.replaceChildren(link("/materials", "All materials"), notice("error", describe(error, "cannot load")));
    return;
  }
  const versions = material.versions.length > 1 ? h("nav", { id: "versions", class: "pager" }, "Versions: ",
    ...material.versions.map((v) => v.version === model?.version ? h("strong", {}, `v${v.version}`)
      : link(`/materials/${material.id}?version=${v.version}`, `v${v.version}`))) : null;
  const head = h("section", { id: "material-head" },
    h("p", {}, link("/materials", "All materials")),
    h("h1", { id: "material-name", "data-title": `Material ${material.name}` }, material.name),
    definitions([
      ["Paint code", material.paint_code ?? "-"], ["Manufacturer", material.manufacturer ?? "-"],
      ["Tags", material.tags.join(", ") || "-"], ["Created", fmtDate(material.created_at)],
      ["Model", model ? `version ${model.version} of ${material.versions.length}, fitted ${fmtDate(model.created_at)}`
        : "not fitted yet"],
    ]),
    material.notes ? h("p", { class: "notes" }, material.notes) : null, versions);
  const parts: HTMLElement[] = [head];
  if (model) {
    const fit = fitOf(model.parameters, model.diagnostics);
    parts.push(qualityReport(fit, model), previews(material.artifacts, model), diagnosticPlots(fit),
               comparePicker(material, model), variantList(material, model));
    const flakes = compressedFlakes(material.artifacts, model);
    if (flakes) parts.push(flakes);
  } else {
    parts.push(notice("info", "No fitted model yet: it appears here when the pipeline has fitted a measurement."));
  }
  parts.push(materialMeasurements(material.id));
  parts.push(h("section", { id: "artifacts" }, h("h2", {}, "Artifacts"), artifactList(material.artifacts)));
  root.replaceChildren(...parts);
}
