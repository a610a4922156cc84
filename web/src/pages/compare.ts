// Two fitted models side by side (/compare?a=MATERIAL:VERSION&b=MATERIAL:VERSION): two versions of a material, or
// two materials. Their parameters, held-out errors, the model curves overlaid, the colour tables on one triangle
// and the preview renders where both have them.

import { describe, type FittedModel, get, type MaterialDetail } from "../api";
import { fmtDate, fmtNumber, fmtPercent, h, link, notice, table } from "../dom";
import { cookTorrance, type Fit, fitOf } from "../plots/model";
import { Chart, extent } from "../plots/svg";
import { colourTriangle } from "../plots/triangle";
import type { Params } from "../router";
import { previewImage, previewRenders } from "./material";

const DEG = Math.PI / 180;
const SIDES = ["A", "B"] as const;
const SIDE_COLOURS = ["#1f77b4", "#ff7f0e"];
const THETA_D_DEG: [number, string, string][] = [[5, "", "solid"], [25, "6 3", "dashed"], [45, "2 3", "dotted"]];

interface Side {
  label: (typeof SIDES)[number];
  material: MaterialDetail;
  model: FittedModel;
  fit: Fit;
}

/** "12:3" -> material 12, version 3; "12" -> material 12, its newest version. */
function parseSpec(spec: string | null): { material: number; version: number | null } | null {
  const match = /^(\d+)(?::(\d+))?$/.exec(spec ?? "");
  return match ? { material: Number(match[1]), version: match[2] ? Number(match[2]) : null } : null;
}

async function load(label: Side["label"], spec: { material: number; version: number | null }): Promise<Side> {
  const material = await get<MaterialDetail>(`/materials/${spec.material}`);
  const version = spec.version ?? material.latest_model?.version;
  if (version === undefined) throw new Error(`${material.name} has no fitted model yet`);
  const model = version === material.latest_model?.version ? material.latest_model
    : await get<FittedModel>(`/materials/${material.id}/models/${version}`);
  return { label, material, model, fit: fitOf(model.parameters, model.diagnostics) };
}

function name(side: Side): string {
  return `${side.material.name} v${side.model.version}`;
}

function sideLink(side: Side): HTMLAnchorElement {
  return link(`/materials/${side.material.id}?version=${side.model.version}`, name(side));
}

/** Rows of [label, value of A, value of B]; a dash where one has none. */
function comparison(id: string, rows: [string, string, string][]): HTMLTableElement {
  return table(["", "A", "B"], rows, { id, class: "compare-table" });
}

function parameterRows(a: Fit, b: Fit): [string, string, string][] {
  const rows: [string, string, string][] = [
    ["Fit", a.success === false ? "failed" : "succeeded", b.success === false ? "failed" : "succeeded"],
    ["Lobes (K)", String(a.brdf?.lobes.length ?? "-"), String(b.brdf?.lobes.length ?? "-")],
    ["kd", fmtNumber(a.brdf?.kd, 4), fmtNumber(b.brdf?.kd, 4)],
  ];
  const lobes = Math.max(a.brdf?.lobes.length ?? 0, b.brdf?.lobes.length ?? 0);
  for (let i = 0; i < lobes; i++) {
    for (const key of ["ks", "m", "F0"] as const) {
      rows.push([`lobe ${i + 1} ${key}`, fmtNumber(a.brdf?.lobes[i]?.[key], 4), fmtNumber(b.brdf?.lobes[i]?.[key], 4)]);
    }
  }
  rows.push(["Colour table", a.colour_table?.kind ?? "-", b.colour_table?.kind ?? "-"],
            ["Optimiser", `${a.method ?? "-"}, ${a.iterations ?? "-"} iterations`,
             `${b.method ?? "-"}, ${b.iterations ?? "-"} iterations`]);
  return rows;
}

/** Held-out errors per lobe count, the colour table's and the training residuals, key by key. */
function errorRows(a: Fit, b: Fit): [string, string, string][] {
  const rows: [string, string, string][] = [];
  const groups: [string, keyof Fit][] = [["held-out error, K =", "lobe_errors"],
                                         ["held-out colour error,", "colour_errors"], ["training residual,", "residuals"]];
  for (const [prefix, field] of groups) {
    const va = (a[field] ?? {}) as Record<string, number | null>;
    const vb = (b[field] ?? {}) as Record<string, number | null>;
    const keys = [...new Set([...Object.keys(va), ...Object.keys(vb)])].sort((x, y) =>
      Number.isNaN(Number(x)) ? x.localeCompare(y) : Number(x) - Number(y));
    for (const key of keys) rows.push([`${prefix} ${key}`, fmtPercent(va[key], 2), fmtPercent(vb[key], 2)]);
  }
  return rows;
}

/** f_CT of both along theta_h, at three theta_d: A blue, B orange; theta_d by the dash. */
function curvePlot(sides: Side[]): SVGSVGElement | HTMLElement {
  const fitted = sides.filter((s) => s.fit.brdf);
  if (!fitted.length) return notice("info", "Neither model has a fitted BRDF, so there are no curves to overlay.");
  const thetaH = Array.from({ length: 171 }, (_, i) => i * 0.5);
  const curves = fitted.map((s) => THETA_D_DEG.map(([td]) => thetaH.map((th) =>
    cookTorrance(s.fit.brdf!, th * DEG, td * DEG))));
  const [ymin, ymax] = extent(curves.flat(2), { log: true, fallback: [1e-3, 1] });
  const chart = new Chart({ id: "plot-compare-curves", title: "The models along theta_h (theta_d 5 solid, 25 dashed, "
    + "45 dotted)", x: { label: "theta_h (degrees)", min: 0, max: 85 },
    y: { label: "f (1/sr)", min: ymin, max: ymax, log: true } });
  fitted.forEach((s, i) => THETA_D_DEG.forEach(([, dash], j) => chart.line(thetaH, curves[i][j], {
    colour: SIDE_COLOURS[SIDES.indexOf(s.label)], dash, cls: `model-curve side-${s.label.toLowerCase()}`,
    name: j === 0 ? `${s.label}: ${name(s)}` : "" })));
  return chart.legend();
}

function trianglePart(sides: Side[]): Node {
  const tables = sides.filter((s) => s.fit.colour_table);
  if (!tables.length) return notice("info", "Neither model has a colour table.");
  const shapes = ["circles", "squares"];
  return colourTriangle(tables.map((s) => ({ table: s.fit.colour_table!,
    name: `${s.label} (${shapes[SIDES.indexOf(s.label)]}): ${name(s)}` })),
    { id: "plot-compare-triangle", title: "Both colour tables in the colour triangle (by theta_h)" });
}

/** The preview renders, environment by environment, where both sides have one. */
function previewPart(sides: Side[]): HTMLElement {
  const renders = sides.map((s) => previewRenders(s.material.artifacts, s.model.version));
  const section = h("section", { id: "compare-previews", class: "card" }, h("h2", {}, "Previews"));
  const environments = renders[0].map((a) => String(a.metadata?.environment))
    .filter((env) => renders[1].some((b) => String(b.metadata?.environment) === env));
  const without = sides.filter((_, i) => !renders[i].length).map((s) => `${s.label} (${name(s)})`);
  if (without.length) {
    section.append(h("p", { class: "hint" }, `No preview of ${without.join(" nor of ")} yet: the pipeline renders `
      + "one after the fit (the pipeline.preview job)."));
  } else if (!environments.length) {
    section.append(h("p", { class: "hint" }, "The two were previewed under different environments."));
  }
  for (const env of environments) {
    section.append(h("div", { class: "preview-images", "data-environment": env }, ...sides.map((s, i) => {
      const render = renders[i].find((a) => String(a.metadata?.environment) === env)!;
      return h("figure", { "data-side": s.label }, previewImage(render, 200),
        h("figcaption", {}, `${s.label}: ${name(s)}, ${env}`));
    })));
  }
  return section;
}

export async function comparePage(root: HTMLElement, _params: Params, query: URLSearchParams): Promise<void> {
  const specs = [parseSpec(query.get("a")), parseSpec(query.get("b"))];
  if (!specs[0] || !specs[1]) {
    root.replaceChildren(h("h1", {}, "Compare"), notice("error", "Pick two models to compare from a material's page "
      + "(the address needs ?a=MATERIAL:VERSION&b=MATERIAL:VERSION)."), link("/materials", "All materials"));
    return;
  }
  root.append(h("p", { class: "hint" }, "Loading..."));
  let sides: Side[];
  try {
    sides = await Promise.all([load("A", specs[0]), load("B", specs[1])]);
  } catch (error) {
    root.replaceChildren(h("h1", {}, "Compare"), notice("error", describe(error, "cannot load the models")),
                         link("/materials", "All materials"));
    return;
  }
  const [a, b] = sides;
  const swap = link(`/compare?a=${b.material.id}:${b.model.version}&b=${a.material.id}:${a.model.version}`, "Swap");
  root.replaceChildren(
    h("section", { id: "compare-head" },
      h("h1", { "data-title": `Compare ${name(a)} with ${name(b)}` }, "Compare ", sideLink(a), " with ", sideLink(b)),
      h("p", {}, swap),
      table(["", "A", "B"], [
        ["Model", sideLink(a), sideLink(b)],
        ["Fitted", fmtDate(a.model.created_at), fmtDate(b.model.created_at)],
        ["Pipeline", a.model.pipeline_version, b.model.pipeline_version],
        ["Paint code", a.material.paint_code ?? "-", b.material.paint_code ?? "-"],
      ], { id: "compare-models", class: "compare-table" })),
    h("section", { class: "card" }, h("h2", {}, "Parameters"), comparison("compare-parameters",
                                                                            parameterRows(a.fit, b.fit))),
    h("section", { class: "card" }, h("h2", {}, "Errors"), comparison("compare-errors", errorRows(a.fit, b.fit))),
    h("section", { id: "compare-plots", class: "plots" }, h("figure", {}, curvePlot(sides)),
      h("figure", {}, trianglePart(sides))),
    previewPart(sides));
}
