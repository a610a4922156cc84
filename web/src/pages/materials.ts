// The material list with search: text, tag, paint code, manufacturer (GET /api/v1/materials), paginated.

import { describe, get, type MaterialPage, type Schemas } from "../api";
import { fmtDate, h, link, notice, table } from "../dom";
import { svg } from "../plots/svg";
import { navigate, type Params } from "../router";

const PAGE_SIZE = 25;
const FILTERS = ["q", "tag", "paint_code", "manufacturer"] as const;

const SWATCH_NAMES: Record<number, string> = { 15: "near specular", 45: "45 degrees", 110: "flop" };

/** The latest model's colour at aspecular 15, 45 and 110 degrees (lit at 45 degrees), side by side. */
function swatch(colours: Schemas["SwatchColour"][] | null): Node {
  if (!colours?.length) return h("span", { class: "hint" }, "-");
  const size = 18;
  const words = colours.map((c) => `${SWATCH_NAMES[c.aspecular_deg] ?? ""} (${c.aspecular_deg} deg) ${c.hex}`.trim());
  return svg("svg", { class: "swatch", width: size * colours.length, height: size, role: "img",
                      viewBox: `0 0 ${size * colours.length} ${size}`, "aria-label": `Colour: ${words.join(", ")}` },
    svg("title", {}, `Colour at ${words.join(", ")}`),
    ...colours.map((c, i) => svg("rect", { x: i * size, y: 0, width: size, height: size, fill: c.hex,
                                           "data-aspecular": c.aspecular_deg })));
}

export async function materialsPage(root: HTMLElement, _params: Params, query: URLSearchParams): Promise<void> {
  const offset = Math.max(0, Number(query.get("offset")) || 0);
  const inputs = {
    q: h("input", { id: "search-q", name: "q", type: "search", placeholder: "name or notes", value: query.get("q") }),
    tag: h("input", { id: "search-tag", name: "tag", placeholder: "tags, comma-separated",
                      value: query.getAll("tag").join(", ") }),
    paint_code: h("input", { id: "search-paint-code", name: "paint_code", placeholder: "paint code",
                             value: query.get("paint_code") }),
    manufacturer: h("input", { id: "search-manufacturer", name: "manufacturer", placeholder: "manufacturer",
                               value: query.get("manufacturer") }),
  };
  const form = h("form", { id: "material-search", class: "filters", role: "search" },
    ...FILTERS.map((name) => inputs[name]), h("button", { type: "submit" }, "Search"));
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    const next = new URLSearchParams();
    for (const name of FILTERS) {
      const value = inputs[name].value.trim();
      if (!value) continue;
      if (name === "tag") value.split(",").map((t) => t.trim()).filter(Boolean).forEach((t) => next.append("tag", t));
      else next.set(name, value);
    }
    navigate(`/materials${next.size ? `?${next}` : ""}`);
  });
  const results = h("div", { id: "material-results" }, h("p", { class: "hint" }, "Loading..."));
  root.append(h("h1", {}, "Materials"), form, results);

  let page: MaterialPage;
  try {
    page = await get<MaterialPage>("/materials", {
      q: query.get("q"), tag: query.getAll("tag"), paint_code: query.get("paint_code"),
      manufacturer: query.get("manufacturer"), limit: PAGE_SIZE, offset,
    });
  } catch (error) {
    results.replaceChildren(notice("error", describe(error, "cannot list materials")));
    return;
  }
  if (page.items.length === 0) {
    results.replaceChildren(notice("info", page.total ? "No materials on this page." : "No material matches."));
    return;
  }
  const rows = page.items.map((m) => [
    link(`/materials/${m.id}`, m.name), swatch(m.swatch), m.paint_code ?? "-", m.manufacturer ?? "-",
    h("span", { class: "tags" }, ...m.tags.map((t) => h("span", { class: "tag" }, t))),
    m.latest_version === null ? "not fitted" : `v${m.latest_version}`, fmtDate(m.created_at),
  ]);
  const pager = (label: string, to: number) => {
    const next = new URLSearchParams(query);
    next.set("offset", String(to));
    return link(`/materials?${next}`, label);
  };
  results.replaceChildren(
    h("p", { id: "material-count", class: "hint" },
      `${page.total} material${page.total === 1 ? "" : "s"}; showing ${offset + 1}-${offset + page.items.length}`),
    table(["Name", "Colour", "Paint code", "Manufacturer", "Tags", "Model", "Created"], rows, { id: "material-table" }),
    h("nav", { class: "pager" },
      offset > 0 ? pager("Previous", Math.max(0, offset - PAGE_SIZE)) : null,
      offset + page.items.length < page.total ? pager("Next", offset + PAGE_SIZE) : null));
}
