// The fit's diagnostics as plots: samples against the model along theta_h, residuals, held-out error per
// lobe count, and the colour table in the colour triangle.

import { h, notice } from "../dom";
import { chiPoints, type ColourTable, cookTorrance, type Fit, isSamples, type Samples } from "./model";
import { Chart, extent } from "./svg";
import { colourTriangle, thetaColour } from "./triangle";

const DEG = Math.PI / 180;
const THETA_D_CURVES_DEG = [5, 25, 45];
const CURVE_COLOURS = ["#1f77b4", "#2ca02c", "#9467bd"];
const EPSILON_FRACTION = 0.01;  // docs/fitting.md section 2: epsilon = 0.01 x the median sample intensity

function median(values: number[]): number {
  const sorted = values.filter(Number.isFinite).sort((a, b) => a - b);
  return sorted.length ? sorted[Math.floor(sorted.length / 2)] : NaN;
}

function modelPlot(fit: Fit, samples: Samples | null): SVGSVGElement {
  const brdf = fit.brdf!;
  const thetaH = Array.from({ length: 181 }, (_, i) => (i / 180) * 85);
  const curves = THETA_D_CURVES_DEG.map((td) => thetaH.map((th) => cookTorrance(brdf, th * DEG, td * DEG)));
  const all = curves.flat().concat(samples ? samples.intensity : []);
  const [ymin, ymax] = extent(all, { log: true, fallback: [1e-3, 1] });
  const chart = new Chart({ id: "plot-theta-h", title: "Samples and model along theta_h",
    x: { label: "theta_h (degrees)", min: 0, max: 85 }, y: { label: "f (1/sr)", min: ymin, max: ymax, log: true } });
  if (samples) {
    const x = samples.theta_h_rad.map((v) => v / DEG);
    const gloss = samples.set?.map((s) => (s === "S_s" ? "#ff7f0e" : "#9a9a9a")) ?? "#9a9a9a";
    chart.points(x, samples.model, { colour: "#d62728", name: "model at each sample", r: 0.9, cls: "model-points" });
    chart.points(x, samples.intensity, { colour: gloss, name: "samples: S_d grey, S_s orange", r: 1.5,
                                         cls: "samples" });
  }
  curves.forEach((ys, i) => chart.line(thetaH, ys, { colour: CURVE_COLOURS[i], cls: "model-curve",
                                                      name: `model, theta_d ${THETA_D_CURVES_DEG[i]} deg` }));
  return chart.legend();
}

function residualPlot(samples: Samples): SVGSVGElement {
  const diffuse = samples.intensity.filter((_, i) => (samples.set?.[i] ?? "S_d") === "S_d");
  const epsilon = EPSILON_FRACTION * median(diffuse.length ? diffuse : samples.intensity);
  const r = samples.model.map((m, i) => (m - samples.intensity[i]) / (m + epsilon));
  const [lo, hi] = extent(r, { fallback: [-1, 1] });
  const bound = Math.max(Math.abs(lo), Math.abs(hi));
  const chart = new Chart({ id: "plot-residuals", title: "Relative residuals (M - s) / (M + epsilon)",
    x: { label: "theta_h (degrees)", min: 0, max: 85 }, y: { label: "residual", min: -bound, max: bound } });
  chart.rule(0);
  chart.points(samples.theta_h_rad.map((v) => v / DEG), r, { r: 1.6, cls: "residuals",
    colour: samples.set?.map((s) => (s === "S_s" ? "#ff7f0e" : "#4c78a8")) ?? "#4c78a8" });
  return chart.el;
}

function lobePlot(fit: Fit): SVGSVGElement {
  const entries = Object.entries(fit.lobe_errors!).sort(([a], [b]) => Number(a) - Number(b));
  const values = entries.map(([, v]) => v ?? NaN);  // null: a K whose error was not finite
  const chart = new Chart({ id: "plot-lobes", title: "Held-out error per lobe count K", height: 240,
    x: { label: "K (lobes)", min: 0, max: entries.length, ticks: false },
    y: { label: "relative RMS error", min: 0, max: Math.max(...values.filter(Number.isFinite), 0.01) * 1.15 } });
  chart.bars(values, entries.map(([k]) => `K=${k}`),
             { highlight: entries.findIndex(([k]) => Number(k) === fit.lobe_count) });
  return chart.el;
}

/** The same chromaticities at a scale that shows their spread: r against g, coloured by theta_h. */
function chromaticityPlot(table: ColourTable): SVGSVGElement {
  const { chi, thetaH } = chiPoints(table);
  const ok = chi.map((c) => c.every(Number.isFinite) && c[0] + c[1] + c[2] > 0);
  const r = chi.map((c) => c[0] / (c[0] + c[1] + c[2]));
  const g = chi.map((c) => c[1] / (c[0] + c[1] + c[2]));
  const [x0, x1] = extent(r.filter((_, i) => ok[i]).concat([1 / 3]), { pad: 0.15 });
  const [y0, y1] = extent(g.filter((_, i) => ok[i]).concat([1 / 3]), { pad: 0.15 });
  const chart = new Chart({ id: "plot-chromaticity", title: "Chromaticity of chi, by theta_h (blue 0, red 90 deg)",
    x: { label: "r = R / (R + G + B)", min: x0, max: x1 }, y: { label: "g", min: y0, max: y1 } });
  chart.points([1 / 3], [1 / 3], { colour: "#000", r: 3, cls: "white-point" });
  chart.points(r, g, { colour: thetaH.map(thetaColour), r: 2.2, cls: "chi-points" });
  return chart.el;
}

/** Every plot the fit's data allow, with a note naming what is missing for the others. */
export function diagnosticPlots(fit: Fit): HTMLElement {
  const box = h("div", { id: "plots", class: "plots" });
  const samples = isSamples(fit.samples) ? fit.samples : null;
  if (fit.brdf) box.append(h("figure", {}, modelPlot(fit, samples)));
  if (samples) box.append(h("figure", {}, residualPlot(samples)));
  if (fit.lobe_errors && Object.keys(fit.lobe_errors).length) box.append(h("figure", {}, lobePlot(fit)));
  if (fit.colour_table) {
    box.append(h("figure", {}, colourTriangle([{ table: fit.colour_table, name: "chi" }])), h("figure", {}, chromaticityPlot(fit.colour_table)));
  }
  const missing: string[] = [];
  if (!fit.brdf) missing.push("no fitted BRDF (the fit failed or the model has no 'brdf')");
  if (!samples) missing.push("no samples in the diagnostics ('samples': theta_h_rad, theta_d_rad, intensity, model), " +
                             "so samples and residuals are not plotted");
  if (!fit.colour_table) missing.push("no colour table");
  const notes = missing.map((m) => notice("info", `This model has ${m}.`));
  return h("section", { id: "diagnostics" }, h("h2", {}, "Fit diagnostics"), ...notes, box);
}
