// The colour editor's triangle: every colour-table entry as a small cross where the map puts it (coloured by its
// theta_h, red where it was brought back into gamut), the original entries as grey dots, and the control points:
// a source (hollow) joined to its target (filled), both draggable with the pointer and movable with the arrow
// keys (Shift: ten times further). The view is the triangle module's zoom to the original data.

import { svg } from "./svg";
import { AREA, HEIGHT, mapping, scaleBar, type Point, pointRg, rgPoint, thetaColour, triangle, WHOLE, WIDTH, zoomTo }
  from "./triangle";
import type { RG } from "../recolour";

export interface Handles {
  sources: RG[];
  targets: RG[];
}

export interface EditorTriangle {
  element: SVGSVGElement;
  /** Redraw the crosses at the edited chromaticities and the control points. */
  update(edited: RG[], outside: boolean[], handles: Handles): void;
}

export interface EditorTriangleOptions {
  original: RG[];
  thetaH: number[];
  /** A handle is being dragged or moved by a key (live); `done` once the move ends (for undo). */
  onMove(kind: "source" | "target", index: number, rg: RG, done: boolean): void;
}

const CROSS = 3;

function crossPath([x, y]: Point): string {
  return `M${(x - CROSS).toFixed(1)} ${y.toFixed(1)}h${2 * CROSS}M${x.toFixed(1)} ${(y - CROSS).toFixed(1)}v${2 * CROSS}`;
}

export function editorTriangle({ original, thetaH, onMove }: EditorTriangleOptions): EditorTriangle {
  const zoom = zoomTo(original.map(rgPoint));
  const view = zoom ? { x0: zoom.x0 - (zoom.x1 - zoom.x0) * 0.25, x1: zoom.x1 + (zoom.x1 - zoom.x0) * 0.25,
                        y0: zoom.y0 - (zoom.y1 - zoom.y0) * 0.25, y1: zoom.y1 + (zoom.y1 - zoom.y0) * 0.25 } : WHOLE;
  const main = mapping(view, AREA);
  const title = "Entries (crosses, by theta_h) and control points";
  const el = svg("svg", { id: "editor-triangle", class: "chart triangle editor", viewBox: `0 0 ${WIDTH} ${HEIGHT}`,
                          role: "group", "aria-label": title },
    svg("title", {}, title),
    svg("text", { x: WIDTH / 2, y: 16, "text-anchor": "middle", class: "chart-title" }, title));
  el.append(svg("clipPath", { id: "editor-clip" }, svg("rect", { x: AREA.left, y: AREA.top,
    width: AREA.right - AREA.left, height: AREA.bottom - AREA.top })));
  const body = svg("g", { "clip-path": "url(#editor-clip)" }, triangle(main.at));
  const [wx, wy] = main.at(rgPoint([1 / 3, 1 / 3]));
  body.append(svg("circle", { cx: wx, cy: wy, r: 3.5, fill: "none", stroke: "#000", class: "white-point" }));
  const originals = svg("g", { class: "original-points" });
  for (const rg of original) {
    const [x, y] = main.at(rgPoint(rg));
    originals.append(svg("circle", { cx: x.toFixed(1), cy: y.toFixed(1), r: 1.3, fill: "#bbb" }));
  }
  const crosses = svg("g", { class: "chi-crosses" });
  const paths = original.map((_, i) => {
    const path = svg("path", { class: "cross", stroke: thetaColour(thetaH[i]), "stroke-width": 1.2 });
    crosses.append(path);
    return path;
  });
  const handles = svg("g", { class: "control-points" });
  body.append(originals, crosses, handles);
  el.append(body);
  if (zoom) scaleBar(el, main.k, "0.01 in r, g");

  let current: Handles = { sources: [], targets: [] };
  const links: SVGLineElement[] = [];
  const circles: [SVGCircleElement, SVGCircleElement][] = [];
  const step = (view.x1 - view.x0) / 200;  // an arrow key moves a handle by half a percent of the view

  function toRg(event: PointerEvent): RG {
    const ctm = el.getScreenCTM();
    if (!ctm) return [NaN, NaN];
    const p = new DOMPoint(event.clientX, event.clientY).matrixTransform(ctm.inverse());
    return pointRg(main.from([p.x, p.y]));
  }

  function handle(kind: "source" | "target", index: number, rg: RG): SVGCircleElement {
    const name = `${kind === "source" ? "Source" : "Target"} of control point ${index + 1} (arrow keys move it)`;
    const circle = svg("circle", { r: kind === "target" ? 6 : 5, class: `handle ${kind}`, tabindex: 0,
      role: "slider", "data-index": index, "data-kind": kind, "aria-label": name,
      "aria-valuetext": `r ${rg[0].toFixed(4)}, g ${rg[1].toFixed(4)}` });
    circle.addEventListener("pointerdown", (event) => {
      event.preventDefault();
      circle.setPointerCapture(event.pointerId);
      circle.focus();
      const move = (e: PointerEvent) => onMove(kind, index, toRg(e), false);
      const up = (e: PointerEvent) => {
        circle.removeEventListener("pointermove", move);
        circle.removeEventListener("pointerup", up);
        circle.removeEventListener("pointercancel", up);
        onMove(kind, index, toRg(e), true);
      };
      circle.addEventListener("pointermove", move);
      circle.addEventListener("pointerup", up);
      circle.addEventListener("pointercancel", up);
    });
    circle.addEventListener("keydown", (event) => {
      const d = step * (event.shiftKey ? 10 : 1);
      const delta: Record<string, Point> = { ArrowLeft: [-d, 0], ArrowRight: [d, 0], ArrowUp: [0, d],
                                             ArrowDown: [0, -d] };
      const move = delta[event.key];
      if (!move) return;
      event.preventDefault();
      const list = kind === "source" ? current.sources : current.targets;
      const [px, py] = rgPoint(list[index]);
      onMove(kind, index, pointRg([px + move[0], py + move[1]]), true);
    });
    return circle;
  }

  function update(edited: RG[], outside: boolean[], next: Handles): void {
    edited.forEach((rg, i) => {
      paths[i].setAttribute("d", crossPath(main.at(rgPoint(rg))));
      paths[i].setAttribute("stroke", outside[i] ? "#d50000" : thetaColour(thetaH[i]));
      paths[i].classList.toggle("out-of-gamut", outside[i]);
    });
    current = { sources: next.sources.map((p) => [...p] as RG), targets: next.targets.map((p) => [...p] as RG) };
    // The handles are kept while their number stays (one being dragged keeps its pointer capture), else redrawn.
    if (links.length !== next.sources.length) {
      handles.replaceChildren();
      links.length = 0;
      circles.length = 0;
      next.sources.forEach((source, i) => {
        const line = svg("line", { class: "handle-link" });
        const pair: [SVGCircleElement, SVGCircleElement] = [handle("source", i, source),
                                                            handle("target", i, next.targets[i])];
        handles.append(line, ...pair);
        links.push(line);
        circles.push(pair);
      });
    }
    next.sources.forEach((source, i) => {
      const s = main.at(rgPoint(source));
      const t = main.at(rgPoint(next.targets[i]));
      links[i].setAttribute("x1", s[0].toFixed(1));
      links[i].setAttribute("y1", s[1].toFixed(1));
      links[i].setAttribute("x2", t[0].toFixed(1));
      links[i].setAttribute("y2", t[1].toFixed(1));
      [source, next.targets[i]].forEach((rg, k) => {
        const [x, y] = k ? t : s;
        circles[i][k].setAttribute("cx", x.toFixed(1));
        circles[i][k].setAttribute("cy", y.toFixed(1));
        circles[i][k].setAttribute("aria-valuetext", `r ${rg[0].toFixed(4)}, g ${rg[1].toFixed(4)}`);
      });
    });
  }

  return { element: el, update };
}
