// A small SVG chart: linear or log axes with ticks and labels, lines, points, bars and a legend.

const NS = "http://www.w3.org/2000/svg";

export function svg<K extends keyof SVGElementTagNameMap>(tag: K, attrs: Record<string, string | number> = {},
    ...children: (SVGElement | string)[]): SVGElementTagNameMap[K] {
  const el = document.createElementNS(NS, tag);
  for (const [name, value] of Object.entries(attrs)) el.setAttribute(name, String(value));
  for (const child of children) el.append(child);
  return el;
}

export interface Axis {
  label: string;
  min: number;
  max: number;
  log?: boolean;
  ticks?: boolean;  // false: no numeric ticks (a bar chart's categories label themselves)
}

export interface ChartOptions {
  id: string;
  title: string;
  x: Axis;
  y: Axis;
  width?: number;
  height?: number;
}

/** [min, max] of the finite values (positive ones only for a log axis), padded; fallback if none. */
export function extent(values: number[], { log = false, pad = 0.05, fallback = [0, 1] } = {}): [number, number] {
  const ok = values.filter((v) => Number.isFinite(v) && (!log || v > 0));
  if (ok.length === 0) return fallback as [number, number];
  let lo = Math.min(...ok);
  let hi = Math.max(...ok);
  if (log) return [lo / 1.5, hi * 1.5];
  if (lo === hi) [lo, hi] = [lo - 1, hi + 1];
  const span = hi - lo;
  return [lo - pad * span, hi + pad * span];
}

function niceTicks(min: number, max: number, count: number): number[] {
  const step0 = (max - min) / count;
  const power = 10 ** Math.floor(Math.log10(step0));
  const step = [1, 2, 5, 10].map((m) => m * power).find((s) => s >= step0) ?? step0;
  const ticks: number[] = [];
  for (let t = Math.ceil(min / step) * step; t <= max + 1e-9 * step; t += step) ticks.push(Math.abs(t) < 1e-12 ? 0 : t);
  return ticks;
}

function logTicks(min: number, max: number): number[] {
  const ticks: number[] = [];
  for (let e = Math.ceil(Math.log10(min)); e <= Math.floor(Math.log10(max)); e++) ticks.push(10 ** e);
  return ticks;
}

function label(value: number): string {
  if (value === 0) return "0";
  const a = Math.abs(value);
  return a >= 1e4 || a < 1e-3 ? value.toExponential(0) : String(Number(value.toPrecision(3)));
}

export class Chart {
  readonly el: SVGSVGElement;
  private readonly plot: SVGGElement;
  private readonly legendItems: [string, string][] = [];
  private readonly w: number;
  private readonly h: number;
  private readonly m = { left: 62, right: 16, top: 28, bottom: 44 };

  constructor(private readonly options: ChartOptions) {
    this.w = options.width ?? 520;
    this.h = options.height ?? 300;
    this.el = svg("svg", { id: options.id, class: "chart", viewBox: `0 0 ${this.w} ${this.h}`, role: "img",
                           "aria-label": options.title });
    this.el.append(svg("title", {}, options.title),
      svg("text", { x: this.w / 2, y: 16, "text-anchor": "middle", class: "chart-title" }, options.title));
    this.axes();
    this.plot = svg("g", { class: "plot" });
    this.el.append(this.plot);
  }

  x(value: number): number {
    const { min, max, log } = this.options.x;
    const t = log ? Math.log(value / min) / Math.log(max / min) : (value - min) / (max - min);
    return this.m.left + t * (this.w - this.m.left - this.m.right);
  }

  y(value: number): number {
    const { min, max, log } = this.options.y;
    const t = log ? Math.log(value / min) / Math.log(max / min) : (value - min) / (max - min);
    return this.h - this.m.bottom - t * (this.h - this.m.top - this.m.bottom);
  }

  private visible(x: number, y: number): boolean {
    const { x: ax, y: ay } = this.options;
    const inside = (v: number, a: Axis) => Number.isFinite(v) && (!a.log || v > 0) && v >= a.min && v <= a.max;
    return inside(x, ax) && inside(y, ay);
  }

  private axes(): void {
    const { x, y } = this.options;
    const g = svg("g", { class: "axes" });
    const x0 = this.m.left;
    const x1 = this.w - this.m.right;
    const y0 = this.h - this.m.bottom;
    const y1 = this.m.top;
    g.append(svg("rect", { x: x0, y: y1, width: x1 - x0, height: y0 - y1, class: "frame" }));
    for (const t of x.ticks === false ? [] : x.log ? logTicks(x.min, x.max) : niceTicks(x.min, x.max, 6)) {
      const px = this.x(t);
      g.append(svg("line", { x1: px, x2: px, y1: y0, y2: y0 + 4, class: "tick" }),
        svg("text", { x: px, y: y0 + 16, "text-anchor": "middle" }, label(t)));
    }
    for (const t of y.log ? logTicks(y.min, y.max) : niceTicks(y.min, y.max, 5)) {
      const py = this.y(t);
      g.append(svg("line", { x1: x0, x2: x1, y1: py, y2: py, class: "grid" }),
        svg("text", { x: x0 - 6, y: py + 4, "text-anchor": "end" }, label(t)));
    }
    g.append(svg("text", { x: (x0 + x1) / 2, y: this.h - 8, "text-anchor": "middle", class: "axis-label" }, x.label),
      svg("text", { x: 14, y: (y0 + y1) / 2, "text-anchor": "middle", class: "axis-label",
                    transform: `rotate(-90 14 ${(y0 + y1) / 2})` }, y.label));
    this.el.append(g);
  }

  /** A polyline through the visible points (broken where a point is not). */
  line(xs: number[], ys: number[], { colour = "#1f77b4", name = "", cls = "series-line", dash = "" } = {}): void {
    let d = "";
    let pen = false;
    xs.forEach((xv, i) => {
      if (!this.visible(xv, ys[i])) {
        pen = false;
        return;
      }
      d += `${pen ? "L" : "M"}${this.x(xv).toFixed(1)},${this.y(ys[i]).toFixed(1)}`;
      pen = true;
    });
    const style: Record<string, string | number> = { d, fill: "none", stroke: colour, "stroke-width": 1.8, class: cls };
    if (dash) style["stroke-dasharray"] = dash;
    if (d) this.plot.append(svg("path", style));
    if (name) this.legendItems.push([name, colour]);
  }

  /** Dots at (x, y); colours one per point or one for all. */
  points(xs: number[], ys: number[], { colour = "#888" as string | string[], name = "", r = 2,
                                       cls = "series-points" } = {}): number {
    const g = svg("g", { class: cls });
    let shown = 0;
    xs.forEach((xv, i) => {
      if (!this.visible(xv, ys[i])) return;
      const fill = Array.isArray(colour) ? colour[i] : colour;
      g.append(svg("circle", { cx: this.x(xv).toFixed(1), cy: this.y(ys[i]).toFixed(1), r, fill }));
      shown++;
    });
    this.plot.append(g);
    if (name) this.legendItems.push([name, Array.isArray(colour) ? "#888" : colour]);
    return shown;
  }

  /** Vertical bars from the axis' minimum (or zero) at category positions 0..n-1. */
  bars(values: number[], names: string[], { colour = "#4c78a8", highlight = -1 } = {}): void {
    const n = values.length;
    const slot = (this.w - this.m.left - this.m.right) / Math.max(n, 1);
    const base = this.y(Math.max(this.options.y.min, this.options.y.log ? this.options.y.min : 0));
    values.forEach((v, i) => {
      const x = this.m.left + i * slot + slot * 0.2;
      const top = Number.isFinite(v) ? this.y(Math.min(Math.max(v, this.options.y.min), this.options.y.max)) : base;
      this.plot.append(svg("rect", { x, y: Math.min(top, base), width: slot * 0.6, height: Math.abs(base - top),
                                     fill: i === highlight ? "#e45756" : colour, class: "bar" }),
        svg("text", { x: x + slot * 0.3, y: this.h - this.m.bottom + 16, "text-anchor": "middle" }, names[i]));
    });
  }

  /** A horizontal reference line. */
  rule(y: number, colour = "#999"): void {
    if (y < this.options.y.min || y > this.options.y.max) return;
    this.plot.append(svg("line", { x1: this.m.left, x2: this.w - this.m.right, y1: this.y(y), y2: this.y(y),
                                   stroke: colour, "stroke-dasharray": "4 3" }));
  }

  legend(): SVGSVGElement {
    const width = 8 + 6.2 * Math.max(0, ...this.legendItems.map(([name]) => name.length)) + 18;
    const x = this.w - this.m.right - width - 4;
    if (this.legendItems.length) {
      this.el.append(svg("rect", { x, y: this.m.top + 4, width, height: this.legendItems.length * 15 + 6,
                                   class: "legend-box" }));
    }
    this.legendItems.forEach(([name, colour], i) => {
      const y = this.m.top + 16 + i * 15;
      this.el.append(svg("rect", { x: x + 6, y: y - 8, width: 10, height: 10, fill: colour }),
        svg("text", { x: x + 20, y: y + 1, class: "legend" }, name));
    });
    return this.el;
  }
}
