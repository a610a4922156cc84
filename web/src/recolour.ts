// The colour editor's affine map of the colour triangle: a line-by-line copy of carpaint/recolour.py (the one
// reference; the server applies that one when a variant is saved). tests/web/test_colour_editor.py checks that
// both give the same chromaticities, tables and solved matrices to 1e-6.
//
// An entry chi = (R, G, B) / I has chromaticity r = R / (R+G+B), g = G / (R+G+B). The map is
// (r', g') = A (r, g) + t, the matrix M = [[a, b, c], [d, e, f]]; the intensity I (the channel mean) is kept.
// An entry mapped outside the triangle moves towards white (1/3, 1/3) onto the triangle's edge.

export type Matrix = [[number, number, number], [number, number, number]];
export type RG = [number, number];

export const IDENTITY: Matrix = [[1, 0, 0], [0, 1, 0]];
const WHITE = 1 / 3;
const RANK_TOLERANCE = 1e-9;

export function chromaticity(rgb: number[]): RG {
  const sum = rgb[0] + rgb[1] + rgb[2];
  return [rgb[0] / sum, rgb[1] / sum];
}

export function applyAffine(m: Matrix, [r, g]: RG): RG {
  return [m[0][0] * r + m[0][1] * g + m[0][2], m[1][0] * r + m[1][1] * g + m[1][2]];
}

/** The point brought into the triangle towards white, and whether it was outside. */
export function intoGamut([r, g]: RG): { rg: RG; outside: boolean } {
  const channels = [r, g, 1 - (r + g)];
  let t = 1;
  let outside = false;
  for (const c of channels) {
    if (c < 0) {
      outside = true;
      t = Math.min(t, WHITE / (WHITE - c));
    }
  }
  if (!outside) return { rg: [r, g], outside };
  return { rg: [WHITE + t * (r - WHITE), WHITE + t * (g - WHITE)], outside };
}

export interface RecolouredEntry {
  chi: number[];
  mapped: RG;  // before it was brought into gamut
  rg: RG;  // after
  outside: boolean;
}

/** One entry recoloured: its intensity kept, brought into gamut. */
export function recolourEntry(chi: number[], m: Matrix): RecolouredEntry {
  const mapped = applyAffine(m, chromaticity(chi));
  const { rg, outside } = intoGamut(mapped);
  const scale = chi[0] + chi[1] + chi[2];  // 3 I
  const rgb = [rg[0], rg[1], 1 - rg[0] - rg[1]].map((c) => Math.max(scale * c, 0));
  return { chi: rgb, mapped, rg, outside };
}

export interface AffineFit {
  matrix: Matrix;
  success: boolean;
  message: string;
  residualRms: number;
}

/** The map taking sources to targets: exact for 3 pairs not on a line, least squares for more (normalised:
 * centred on the sources' mean, scaled to unit RMS; the rank checked as carpaint's solve_affine does). */
export function solveAffine(source: RG[], target: RG[]): AffineFit {
  const n = source.length;
  if (n < 3) return { matrix: IDENTITY, success: false, message: `${n} control-point pairs: an affine map needs at `
    + "least 3", residualRms: NaN };
  const cx = source.reduce((s, p) => s + p[0], 0) / n;
  const cy = source.reduce((s, p) => s + p[1], 0) / n;
  const scale = Math.sqrt(source.reduce((s, p) => s + (p[0] - cx) ** 2 + (p[1] - cy) ** 2, 0) / n) || 1;
  const xs = source.map((p) => (p[0] - cx) / scale);
  const ys = source.map((p) => (p[1] - cy) / scale);
  // Normal equations of the design [x, y, 1]: centred, so the constant column is orthogonal to x and y.
  let sxx = 0, sxy = 0, syy = 0;
  for (let i = 0; i < n; i++) {
    sxx += xs[i] * xs[i];
    sxy += xs[i] * ys[i];
    syy += ys[i] * ys[i];
  }
  // singular values of the design: sqrt of the eigenvalues of [[sxx, sxy], [sxy, syy]] and of n
  const mean = (sxx + syy) / 2;
  const root = Math.sqrt(((sxx - syy) / 2) ** 2 + sxy * sxy);
  const singular = [Math.sqrt(mean + root), Math.sqrt(Math.max(mean - root, 0)), Math.sqrt(n)];
  if (Math.min(...singular) < RANK_TOLERANCE * Math.max(...singular)) {
    return { matrix: IDENTITY, success: false, message: "the source points lie on one line: three not on a line "
      + "define the map", residualRms: NaN };
  }
  const det = sxx * syy - sxy * sxy;
  const rows: [number, number, number][] = [0, 1].map((k) => {
    let sxt = 0, syt = 0, st = 0;
    for (let i = 0; i < n; i++) {
      sxt += xs[i] * target[i][k];
      syt += ys[i] * target[i][k];
      st += target[i][k];
    }
    const a = (syy * sxt - sxy * syt) / det / scale;
    const b = (sxx * syt - sxy * sxt) / det / scale;
    return [a, b, st / n - a * cx - b * cy];
  });
  const matrix = rows as Matrix;
  let sq = 0;
  source.forEach((p, i) => {
    const q = applyAffine(matrix, p);
    sq += (q[0] - target[i][0]) ** 2 + (q[1] - target[i][1]) ** 2;
  });
  return { matrix, success: true, message: `solved from ${n} pairs`, residualRms: Math.sqrt(sq / (2 * n)) };
}
