// The fitted model as `paintlab fit` writes it (carpaint/fit/result.py, FIT.json) and f_CT evaluated from it.
//
// f_CT is carpaint/brdf.py's multi-lobe Cook-Torrance in the AxF convention (DESIGN.md eq. 1):
//   f_CT = kd/pi + sum_k ks_k D(theta_h; m_k) F(wo.h; F0_k) G / (pi (n.wi)(n.wo))
//   D = exp(-tan^2 theta_h / m^2) / (m^2 cos^4 theta_h),  F = F0 + (1 - F0)(1 - wo.h)^5,
//   G = min(1, 2 (n.h)(n.wo)/(wo.h), 2 (n.h)(n.wi)/(wo.h)).
// The plots evaluate it in the plane of incidence: h at theta_h from the normal, wi and wo at theta_d either side.

import type { Schemas } from "../api";

// FIT.json's types are the API's (store/fit_file.py's FitFile, generated into generated/api.d.ts).
export type FitFile = Schemas["FitFile"];
export type Lobe = Schemas["FitLobe"];
export type Brdf = Schemas["FitBrdf"];
export type ColourTable = Schemas["HalfDiffColourTable"] | Schemas["ScatteredColourTable"];

/** Samples for the plots: one entry per sample (a subsample of S_d and S_s), the fit's model value beside each. */
export interface Samples {
  theta_h_rad: number[];
  theta_d_rad: number[];
  intensity: number[];
  model: number[];
  set?: string[];
}

/** What the plots read: FIT.json's fields (any may be missing in a model stored without the schema, or be
 * found in its diagnostics instead) and the samples the pipeline keeps in the diagnostics. */
export type Fit = Partial<Pick<FitFile, "success" | "status" | "message" | "brdf" | "lobe_count" | "lobe_errors" |
  "colour_table" | "colour_errors" | "residuals" | "sample_counts" | "iterations" | "method" | "warnings" |
  "details">> & { samples?: Samples };

const FIELDS: (keyof Fit)[] = ["success", "status", "message", "brdf", "lobe_count", "lobe_errors", "colour_table",
  "colour_errors", "residuals", "sample_counts", "iterations", "method", "warnings", "details", "samples"];

/** The fit's fields, from the model's parameters (FIT.json) or, where they lack one, its diagnostics. */
export function fitOf(parameters: Record<string, unknown>, diagnostics: Record<string, unknown>): Fit {
  const fit: Record<string, unknown> = {};
  for (const field of FIELDS) {
    const value = parameters[field] ?? diagnostics[field];
    if (value !== undefined) fit[field] = value;
  }
  if (!fit.brdf && typeof parameters.kd === "number" && Array.isArray(parameters.lobes)) {
    fit.brdf = { kd: parameters.kd, lobes: parameters.lobes };  // a bare f_CT as parameters
  }
  return fit as Fit;
}

export function isSamples(value: unknown): value is Samples {
  const s = value as Samples;
  return !!s && ["theta_h_rad", "theta_d_rad", "intensity", "model"].every(
    (k) => Array.isArray((s as unknown as Record<string, unknown>)[k])) && s.theta_h_rad.length === s.model.length;
}

/** f_CT in 1/sr with h at thetaH and wi, wo at thetaD either side of it in the plane of incidence; 0 below. */
export function cookTorrance(brdf: Brdf, thetaHRad: number, thetaDRad: number): number {
  const cosI = Math.cos(thetaHRad + thetaDRad);
  const cosO = Math.cos(thetaHRad - thetaDRad);
  if (cosI <= 0 || cosO <= 0) return 0;
  const cosH = Math.min(Math.max(Math.cos(thetaHRad), 1e-9), 1);
  const oDotH = Math.min(Math.max(Math.cos(thetaDRad), 1e-9), 1);
  const tan2H = (1 - cosH * cosH) / (cosH * cosH);
  const g = Math.min(1, 2 * cosH * cosO / oDotH, 2 * cosH * cosI / oDotH);
  const schlick = (1 - oDotH) ** 5;
  let value = brdf.kd / Math.PI;
  for (const { ks, m, F0 } of brdf.lobes) {
    const d = Math.exp(-tan2H / (m * m)) / (m * m * cosH ** 4);
    value += ks * d * (F0 + (1 - F0) * schlick) * g / (Math.PI * cosI * cosO);
  }
  return value;
}

/** The colour table's chi values (RGB, mean 1) with the theta_h (radians) of each. */
export function chiPoints(table: ColourTable): { chi: number[][]; thetaH: number[] } {
  if (table.kind === "half-diff") {
    const chi: number[][] = [];
    const thetaH: number[] = [];
    table.chi.forEach((row, i) => row.forEach((rgb) => {
      chi.push(rgb);
      thetaH.push(table.theta_h_nodes_rad[i]);
    }));
    return { chi, thetaH };
  }
  return { chi: table.chi, thetaH: table.points_rad.map((p) => p[0]) };
}
