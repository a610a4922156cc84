// The Maxwell colour triangle: a chromaticity (r, g, b summing to 1) drawn as the weighted mean of the corners
// R, G, B. One or more colour tables share it (a comparison puts two on one triangle, circles and squares). The
// view zooms to the data, so a silver paint's chromaticities (all within a hundredth of white) spread over the
// plot instead of collapsing into one dot; an inset then shows the whole triangle with the zoomed region marked.

import { chiPoints, type ColourTable } from "./model";
import { svg } from "./svg";

const DEG = Math.PI / 180;
const SQRT3_2 = Math.sqrt(3) / 2;
export const WIDTH = 520;
export const HEIGHT = 320;
export const AREA = { left: 16, right: WIDTH - 16, top: 30, bottom: HEIGHT - 26 };
const INSET = { side: 120, right: WIDTH - 10, top: 30 };
const MIN_SPAN = 0.02;  // the smallest zoomed view, in triangle sides: a 2 % spread of r, g fills the plot
const FULL_FRACTION = 0.5;  // data spanning more than half the triangle: show the whole triangle, no inset
const MARKERS = ["circle", "square"] as const;

/** Blue (theta_h = 0) to red (theta_h = 90 degrees). */
export function thetaColour(thetaHRad: number): string {
  const t = Math.min(Math.max(thetaHRad / (90 * DEG), 0), 1);
  return `hsl(${Math.round(240 * (1 - t))}, 75%, 45%)`;
}

export interface TriangleSeries {
  table: ColourTable;
  name: string;
}

export type Point = [number, number];

/** A chromaticity's place in the unit triangle (R at the origin, B at (1, 0), G at the top; y up); null if the
 * RGB is not finite or sums to zero or less. */
export function trianglePoint(rgb: number[]): Point | null {
  const sum = rgb[0] + rgb[1] + rgb[2];
  if (!rgb.every(Number.isFinite) || !(sum > 0)) return null;
  const g = rgb[1] / sum;
  const b = rgb[2] / sum;
  return [0.5 * g + b, SQRT3_2 * g];
}

export interface View {
  x0: number;
  y0: number;
  x1: number;
  y1: number;
}

/** A view of the given points and the white point, padded and no smaller than MIN_SPAN; null for the whole. */
export function zoomTo(points: Point[]): View | null {
  const white = trianglePoint([1, 1, 1])!;
  const xs = points.map((p) => p[0]).concat(white[0]);
  const ys = points.map((p) => p[1]).concat(white[1]);
  let [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const span = Math.max(x1 - x0, y1 - y0, MIN_SPAN);
  if (span > FULL_FRACTION) return null;
  const pad = 0.12 * span;
  const cx = (x0 + x1) / 2;
  const cy = (y0 + y1) / 2;
  const half = span / 2 + pad;
  [x0, x1, y0, y1] = [cx - half, cx + half, cy - half, cy + half];
  return { x0, x1, y0, y1 };
}

/** A mapping of a view onto a pixel box, keeping the aspect (centred). */
export function mapping(view: View, box: { left: number; right: number; top: number; bottom: number }) {
  const k = Math.min((box.right - box.left) / (view.x1 - view.x0), (box.bottom - box.top) / (view.y1 - view.y0));
  const ox = (box.left + box.right) / 2 - k * (view.x0 + view.x1) / 2;
  const oy = (box.top + box.bottom) / 2 + k * (view.y0 + view.y1) / 2;
  return { k, at: ([x, y]: Point): Point => [ox + k * x, oy - k * y],
           from: ([px, py]: Point): Point => [(px - ox) / k, (oy - py) / k] };
}

/** The triangle's place of a chromaticity (r, g) (b = 1 - r - g), and back. */
export function rgPoint([r, g]: [number, number]): Point {
  return [1 - r - 0.5 * g, SQRT3_2 * g];
}

export function pointRg([x, y]: Point): [number, number] {
  const g = y / SQRT3_2;
  return [1 - x - 0.5 * g, g];
}

/** The whole triangle with a margin, the view when the data spread over most of it. */
export const WHOLE: View = { x0: -0.06, x1: 1.06, y0: -0.06, y1: SQRT3_2 + 0.06 };

export const CORNERS: [string, Point][] = [["R", [0, 0]], ["G", [0.5, SQRT3_2]], ["B", [1, 0]]];

/** A scale bar of 0.01 in r, g (a hundredth of the triangle's side) at the plot's bottom left; ``k``: px per unit. */
export function scaleBar(el: SVGElement, k: number, label: string): void {
  const y = AREA.bottom - 6;
  el.append(svg("line", { x1: AREA.left + 4, x2: AREA.left + 4 + 0.01 * k, y1: y, y2: y, stroke: "#000",
                          "stroke-width": 2, class: "scale-bar" }),
    svg("text", { x: AREA.left + 4, y: y - 5 }, label));
}

export function triangle(at: (p: Point) => Point, cls = "frame"): SVGPolygonElement {
  return svg("polygon", { points: CORNERS.map(([, p]) => at(p).map((v) => v.toFixed(1)).join(",")).join(" "), class: cls });
}

function marker(kind: (typeof MARKERS)[number], [x, y]: Point, r: number, fill: string): SVGElement {
  return kind === "circle"
    ? svg("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r, fill })
    : svg("rect", { x: (x - r).toFixed(1), y: (y - r).toFixed(1), width: 2 * r, height: 2 * r, fill,
                    stroke: "#222", "stroke-width": 0.5 });
}

/** The colour tables' chi in the colour triangle, each point coloured by its theta_h, zoomed to the data. */
export function colourTriangle(series: TriangleSeries[], { id = "plot-triangle",
    title = "Colour table chi in the colour triangle (by theta_h)" } = {}): SVGSVGElement {
  const placed = series.map((s) => {
    const { chi, thetaH } = chiPoints(s.table);
    const points: Point[] = [];
    const colours: string[] = [];
    chi.forEach((rgb, i) => {
      const p = trianglePoint(rgb);
      if (p) {
        points.push(p);
        colours.push(thetaColour(thetaH[i]));
      }
    });
    return { points, colours };
  });
  const zoom = zoomTo(placed.flatMap((s) => s.points));
  const whole = WHOLE;
  const main = mapping(zoom ?? whole, AREA);
  const factor = zoom ? (whole.x1 - whole.x0) / (zoom.x1 - zoom.x0) : 1;
  const el = svg("svg", { id, class: "chart triangle", viewBox: `0 0 ${WIDTH} ${HEIGHT}`, role: "img",
                          "aria-label": title, "data-zoom": factor.toFixed(2) },
    svg("title", {}, title),
    svg("text", { x: WIDTH / 2, y: 16, "text-anchor": "middle", class: "chart-title" }, title));
  const clipId = `${id}-clip`;
  el.append(svg("clipPath", { id: clipId }, svg("rect", { x: AREA.left, y: AREA.top, width: AREA.right - AREA.left,
                                                        height: AREA.bottom - AREA.top })));
  const body = svg("g", { "clip-path": `url(#${clipId})` }, triangle(main.at));
  el.append(body);
  if (!zoom) {
    for (const [name, p] of CORNERS) {
      const [x, y] = main.at(p);
      el.append(svg("text", { x: x + (name === "B" ? -8 : name === "G" ? -4 : 0), y: y + (name === "G" ? -4 : 14) },
                    name));
    }
  }
  const white = trianglePoint([1, 1, 1])!;
  const [wx, wy] = main.at(white);
  body.append(svg("circle", { cx: wx, cy: wy, r: 3.5, fill: "none", stroke: "#000", class: "white-point" }));
  const r = zoom ? 2.6 : 2;
  placed.forEach((s, i) => {
    const dots = svg("g", { class: "chi-points", "data-series": i });
    s.points.forEach((p, j) => dots.append(marker(MARKERS[i % MARKERS.length], main.at(p), r, s.colours[j])));
    body.append(dots);
  });
  if (zoom) {
    scaleBar(el, main.k, `0.01 (zoomed x${factor.toFixed(0)}; inset: the whole triangle)`);
    const box = { left: INSET.right - INSET.side, right: INSET.right, top: INSET.top,
                  bottom: INSET.top + INSET.side * SQRT3_2 + 12 };
    const small = mapping(whole, box);
    const inset = svg("g", { class: "inset" },
      svg("rect", { x: box.left - 4, y: box.top - 4, width: box.right - box.left + 8, height: box.bottom - box.top + 8,
                    class: "legend-box" }),
      triangle(small.at));
    const [sx, sy] = small.at(white);
    inset.append(svg("circle", { cx: sx, cy: sy, r: 1.5, fill: "none", stroke: "#000" }));
    placed.forEach((s) => s.points.forEach((p, j) => {
      const [x, y] = small.at(p);
      inset.append(svg("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 0.8, fill: s.colours[j] }));
    }));
    const [ax, ay] = small.at([zoom.x0, zoom.y1]);
    const [bx, by] = small.at([zoom.x1, zoom.y0]);
    inset.append(svg("rect", { x: ax, y: ay, width: Math.max(bx - ax, 2), height: Math.max(by - ay, 2),
                               fill: "none", stroke: "#d62728", class: "zoom-region" }));
    el.append(inset);
  }
  if (series.length > 1) {
    series.forEach((s, i) => {  // top left, where a view centred on the data leaves room
      const y = AREA.top + 12 + i * 14;
      el.append(marker(MARKERS[i % MARKERS.length], [AREA.left + 6, y - 4], 3.5, "#888"),
        svg("text", { x: AREA.left + 14, y, class: "legend" }, s.name));
    });
  }
  return el;
}
