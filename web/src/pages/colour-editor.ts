// The designers' colour editor (/materials/:id/edit?version=N&variant=ID): recolour a fitted model on the colour
// triangle with an affine map (DESIGN.md eq. 7) defined by control points or typed, see it live, take the flakes
// of another paint, and save the edit as a new variant (POST /materials/:id/variants). The map is applied here by
// web/src/recolour.ts for the live view; the server applies carpaint.recolour (the reference) when saving, and
// its Delta E 2000 at aspecular 15, 45 and 110 degrees comes from POST .../variants/preview.

import { describe, type FittedModel, get, type MaterialDetail, type MaterialPage, post, type Variant,
  type VariantResult } from "../api";
import { fill, fmtNumber, h, link, notice, table as htmlTable } from "../dom";
import { editorTriangle, type Handles } from "../plots/editor-triangle";
import { chiPoints, type ColourTable, fitOf } from "../plots/model";
import { applyAffine, chromaticity, IDENTITY, type Matrix, type RG, recolourEntry, solveAffine } from "../recolour";
import { navigate, type Params } from "../router";
import { can } from "../session";
import { livePreview } from "../preview/live-preview";

const PREVIEW_DELAY_MS = 250;  // the server's Delta E after the designer stops moving for this long
const HISTORY = 200;
const ASPECULAR_NAMES: Record<number, string> = { 15: "near specular", 45: "45 degrees", 110: "flop" };
const MATRIX_NAMES = ["a", "b", "c", "d", "e", "f"] as const;

/** Three control points around the entries' mean, spread like the data (at least 0.01 apart). */
function defaultSources(points: RG[]): RG[] {
  const n = points.length || 1;
  const cr = points.reduce((s, p) => s + p[0], 0) / n;
  const cg = points.reduce((s, p) => s + p[1], 0) / n;
  const spread = Math.max(0.01, ...points.map((p) => Math.hypot(p[0] - cr, p[1] - cg)));
  return [0, 1, 2].map((k) => {
    const angle = Math.PI / 2 + (2 * Math.PI * k) / 3;
    return [cr + 0.6 * spread * Math.cos(angle), cg + 0.6 * spread * Math.sin(angle)] as RG;
  });
}

/** The edited table: the same nodes (or points), each entry recoloured. */
function editedTable(table: ColourTable, edited: number[][]): ColourTable {
  if (table.kind === "half-diff") {
    const width = table.theta_d_nodes_rad.length;
    return { ...table, chi: table.chi.map((row, i) => row.map((_, j) => edited[i * width + j])) };
  }
  return { ...table, chi: edited };
}

function entries(n: number, one = "entry", many = "entries"): string {
  return `${n} ${n === 1 ? one : many}`;
}

function copy(state: Handles): Handles {
  return { sources: state.sources.map((p) => [...p] as RG), targets: state.targets.map((p) => [...p] as RG) };
}

export async function colourEditorPage(root: HTMLElement, params: Params, query: URLSearchParams):
    Promise<() => void> {
  const progress = h("p", { id: "editor-progress", class: "hint", role: "status" }, "Fetching the material...");
  void import("three").catch(() => {});  // the preview's renderer loads meanwhile (the preview says if it fails)
  root.append(h("h1", { "data-title": "Colour editor" }, "Colour editor"), progress);
  let material: MaterialDetail;
  let model: FittedModel | null;
  let variant: Variant | null = null;
  try {
    const variantId = query.get("variant");
    const [m, v] = await Promise.all([get<MaterialDetail>(`/materials/${encodeURIComponent(params.id)}`),
      variantId ? get<Variant>(`/variants/${encodeURIComponent(variantId)}`) : Promise.resolve(null)]);
    material = m;
    variant = v;
    const wanted = variant?.fitted_model_version ?? (Number(query.get("version")) || material.latest_model?.version);
    progress.textContent = `Fetching the fitted model v${wanted ?? "-"} (its BRDF and colour table)...`;
    model = wanted && wanted !== material.latest_model?.version
      ? await get<FittedModel>(`/materials/${material.id}/models/${wanted}`) : material.latest_model;
  } catch (error) {
    root.replaceChildren(link("/materials", "All materials"), notice("error", describe(error, "cannot load")));
    return () => {};
  }
  const fit = model ? fitOf(model.parameters, model.diagnostics) : null;
  if (!model || !fit?.colour_table || !fit.brdf) {
    root.replaceChildren(h("p", {}, link(`/materials/${material.id}`, material.name)),
      h("h1", {}, "Colour editor"),
      notice("info", model ? "This fitted model has no colour table and BRDF to edit (a failed fit)."
        : "No fitted model yet: the editor recolours a fitted model."));
    return () => {};
  }
  const version = model.version;
  // A variant with an edited table of its own is recoloured from that table (the server applies the map to it).
  const ownTable = variant?.edit.colour_table ?? null;
  const table: ColourTable = ownTable ?? fit.colour_table;
  const base = ownTable ? { colour_table: ownTable } : {};
  const brdf = fit.brdf;
  const { chi, thetaH } = chiPoints(table);
  const original = chi.map((rgb) => chromaticity(rgb));

  // --- state: control points (sources -> targets), undo and redo -------------------------------------------
  const history: Handles[] = [];
  let at = -1;
  let state: Handles;
  if (variant?.edit.chromaticity_map?.control_points?.length) {
    const points = variant.edit.chromaticity_map.control_points;
    state = { sources: points.map((p) => [p.source[0], p.source[1]] as RG),
              targets: points.map((p) => [p.target[0], p.target[1]] as RG) };
  } else {
    const sources = defaultSources(original);
    const m = (variant?.edit.chromaticity_map?.matrix as Matrix | undefined) ?? IDENTITY;
    state = { sources, targets: sources.map((s) => applyAffine(m, s)) };
  }
  let matrix: Matrix = IDENTITY;
  let edited: number[][] = chi;

  // --- the page's parts ------------------------------------------------------------------------------------
  const triangle = editorTriangle({ original, thetaH, onMove: (kind, index, rg, done) => {
    if (!Number.isFinite(rg[0]) || !Number.isFinite(rg[1])) return;
    const next = copy(state);
    (kind === "source" ? next.sources : next.targets)[index] = rg;
    if (!solveAffine(next.sources, next.targets).success) return;  // a move that would put sources on a line
    set(next, done);
  } });
  const gamut = h("p", { id: "gamut-warning", class: "notice unavailable", role: "status", hidden: true });
  const solveNote = h("p", { id: "solve-note", class: "hint" });
  const inputs = MATRIX_NAMES.map((name) => h("input", { id: `m-${name}`, name, type: "number", step: "0.001",
                                                         inputmode: "decimal", "aria-label": `matrix entry ${name}` }));
  const matrixForm = h("form", { id: "matrix-form", class: "matrix" },
    h("p", { class: "hint" }, "r' = a r + b g + c,  g' = d r + e g + f  (type, then Enter or Apply)"),
    h("div", { class: "matrix-grid" }, ...inputs.map((input, i) => h("label", {}, `${MATRIX_NAMES[i]} `, input))),
    h("button", { type: "submit", id: "apply-matrix" }, "Apply matrix"));
  matrixForm.addEventListener("submit", (event) => {
    event.preventDefault();
    const values = inputs.map((input) => Number(input.value));
    if (!values.every(Number.isFinite)) return;
    const m: Matrix = [[values[0], values[1], values[2]], [values[3], values[4], values[5]]];
    set({ sources: state.sources, targets: state.sources.map((s) => applyAffine(m, s)) }, true);
  });
  const button = (id: string, text: string, action: () => void, title = "") => {
    const b = h("button", { type: "button", id, title: title || null }, text);
    b.addEventListener("click", action);
    return b;
  };
  const undo = button("undo", "Undo", () => step(-1), "Ctrl+Z");
  const redo = button("redo", "Redo", () => step(1), "Ctrl+Shift+Z or Ctrl+Y");
  const reset = button("reset", "Reset", () => set({ sources: state.sources, targets: state.sources }, true),
                       "the identity: the colours as fitted");
  const addPoint = button("add-point", "Add control point", () => {
    const s = defaultSources(original)[0];
    const jitter: RG = [s[0] + 0.003 * (state.sources.length % 3), s[1] - 0.002 * state.sources.length];
    set({ sources: [...state.sources, jitter], targets: [...state.targets, applyAffine(matrix, jitter)] }, true);
  });
  const removePoint = button("remove-point", "Remove last point", () => {
    if (state.sources.length > 3) set({ sources: state.sources.slice(0, -1), targets: state.targets.slice(0, -1) },
                                      true);
  });

  const deltaBody = h("div", { id: "delta-e", "aria-live": "polite" }, h("p", { class: "hint" }, "Computing..."));
  const preview = livePreview({ brdf, onError: (text) => previewBox.append(notice("unavailable", text)) });
  const previewBox = h("section", { id: "live-preview", class: "card" }, h("h2", {}, "Preview"), preview.element);

  // --- combine: the flakes of another paint ----------------------------------------------------------------
  const flakesSearch = h("input", { id: "flakes-search", type: "search", placeholder: "search materials",
                                    "aria-label": "search materials for flakes" });
  const flakesSelect = h("select", { id: "flakes-from", "aria-label": "take the flakes from" },
    h("option", { value: "" }, "this paint's own flakes"));
  if (variant?.flakes_from) {
    const f = variant.flakes_from;
    flakesSelect.append(h("option", { value: `${f.material_id}:${f.version}`, selected: true },
                          `material ${f.material_id}, v${f.version}`));
  }
  let searchTicket = 0;
  const searchFlakes = async () => {
    const ticket = ++searchTicket;
    const page = await get<MaterialPage>("/materials", { q: flakesSearch.value.trim(), limit: 25 });
    if (ticket !== searchTicket) return;
    const keep = flakesSelect.value;
    flakesSelect.replaceChildren(h("option", { value: "" }, "this paint's own flakes"),
      ...page.items.filter((m) => m.latest_version !== null && m.id !== material.id).map((m) =>
        h("option", { value: `${m.id}:${m.latest_version}` }, `${m.name}, v${m.latest_version}`)));
    if ([...flakesSelect.options].some((o) => o.value === keep)) flakesSelect.value = keep;
  };
  flakesSearch.addEventListener("input", () => void searchFlakes().catch(() => {}));

  // --- save ------------------------------------------------------------------------------------------------
  const writer = can("variants:write");
  const name = h("input", { id: "variant-name", type: "text", maxlength: 200, required: true,
    value: variant ? `${variant.name} (edited)` : `${material.name}, recoloured`, "aria-label": "variant name" });
  const save = h("button", { type: "submit", id: "save-variant", disabled: !writer }, "Save as new variant");
  const saved = h("div", { id: "save-result", "aria-live": "polite" });
  const saveForm = h("form", { id: "save-form", class: "filters" }, name, save);
  saveForm.addEventListener("submit", (event) => {
    event.preventDefault();
    if (!writer) return;
    const flakes = flakesSelect.value ? flakesSelect.value.split(":").map(Number) : null;
    const body = {
      name: name.value.trim(), fitted_model_version: version,
      edit: { ...base, chromaticity_map: { matrix, control_points: state.sources.map((s, i) => ({ source: s,
                                                                                          target: state.targets[i] })) } },
      flakes_from: flakes ? { material_id: flakes[0], version: flakes[1] } : null,
    };
    save.disabled = true;
    post<Variant>(`/materials/${material.id}/variants`, body).then((v) => {
      saved.replaceChildren(notice("info", `Saved as variant ${v.id}, "${v.name}"`),
        h("p", {}, link(`/materials/${material.id}#variants`, "Back to the material's variants")));
      saved.dataset.variantId = String(v.id);
    }).catch((error) => saved.replaceChildren(notice("error", describe(error, "cannot save"))))
      .finally(() => { save.disabled = false; });
  });

  fill(root,
    h("p", {}, link(`/materials/${material.id}`, `${material.name}`), " / colour editor"),
    h("h1", { id: "editor-title", "data-title": `Colour editor: ${material.name}` },
      `Colour editor: ${material.name} v${version}`),
    variant ? h("p", { class: "hint" }, `Opened from variant ${variant.id}, "${variant.name}"`
      + (ownTable ? ", recolouring its own edited colour table." : ".")) : null,
    h("div", { class: "editor-layout" },
      h("section", { id: "editor-map", class: "card" }, h("h2", {}, "Colour triangle"),
        h("p", { class: "hint" }, `${entries(chi.length, "colour-table entry", "colour-table entries")} (${table.kind} table). Drag a control `
          + "point's source (hollow) onto a colour and its target (filled) where that colour should go; three "
          + "points define the map, more are solved in least squares. Arrow keys move a focused point."),
        triangle.element, gamut, solveNote,
        h("div", { class: "buttons" }, undo, redo, reset, addPoint, removePoint), matrixForm),
      h("div", { class: "editor-side" }, previewBox,
        h("section", { id: "editor-delta", class: "card" }, h("h2", {}, "Colour difference (CIE Delta E 2000)"),
          deltaBody),
        h("section", { id: "editor-combine", class: "card" }, h("h2", {}, "Flakes"),
          h("p", { class: "hint" }, "Keep this paint's colours and BRDF, take the flakes of another paint."),
          flakesSearch, flakesSelect),
        h("section", { id: "editor-save", class: "card" }, h("h2", {}, "Save"),
          writer ? null : h("p", { id: "save-hint", class: "hint" }, "You can look but not save: saving a variant "
            + "needs the variants:write scope (designers and admins)."),
          saveForm, saved))));

  // --- updating --------------------------------------------------------------------------------------------
  let timer: number | undefined;
  let previewTicket = 0;
  function askServer(delayMs = PREVIEW_DELAY_MS): void {
    window.clearTimeout(timer);
    timer = window.setTimeout(() => {
      const ticket = ++previewTicket;
      deltaBody.setAttribute("aria-busy", "true");
      post<VariantResult>(`/materials/${material.id}/variants/preview`, {
        fitted_model_version: version, edit: { ...base, chromaticity_map: { matrix } } }).then((result) => {
        if (ticket !== previewTicket) return;
        deltaBody.removeAttribute("aria-busy");
        deltaBody.dataset.matrix = JSON.stringify(matrix);
        deltaBody.replaceChildren(result.delta_e ? htmlTable(["Angle", "Delta E 2000"], result.delta_e.map((d) =>
          [`${d.aspecular_deg} deg (${ASPECULAR_NAMES[d.aspecular_deg] ?? ""})`, fmtNumber(d.delta_e_2000, 3)]),
          { id: "delta-e-table" }) : h("p", { class: "hint" }, "-"),
          h("p", { class: "hint" }, `Lit at 45 degrees, seen at the aspecular angles of multi-angle instruments; the `
            + `server counts ${entries(result.out_of_gamut_entries)} brought into gamut.`));
      }).catch((error) => {
        if (ticket !== previewTicket) return;
        deltaBody.replaceChildren(notice("error", describe(error, "no colour difference")));
      });
    }, delayMs);
  }

  function draw(): void {
    const fitted = solveAffine(state.sources, state.targets);
    matrix = fitted.success ? fitted.matrix : IDENTITY;
    const done = chi.map((rgb) => recolourEntry(rgb, matrix));
    edited = done.map((d) => d.chi);
    const outside = done.map((d) => d.outside);
    const out = outside.filter(Boolean).length;
    triangle.update(done.map((d) => d.rg), outside, state);
    triangle.element.dataset.edited = JSON.stringify(edited);
    triangle.element.dataset.matrix = JSON.stringify(matrix);
    triangle.element.dataset.points = JSON.stringify(state);
    gamut.hidden = out === 0;
    gamut.textContent = out ? `${entries(out)} brought into gamut: the map took them outside the colour `
      + "triangle, so they were moved towards white onto its edge (shown red)." : "";
    gamut.dataset.count = String(out);
    solveNote.textContent = state.sources.length > 3
      ? `Least squares over ${state.sources.length} points: RMS residual ${fmtNumber(fitted.residualRms, 3)}.` : "";
    if (!document.activeElement?.closest("#matrix-form")) {  // not while the designer types a matrix
      inputs.forEach((input, i) => { input.value = String(Number(matrix[i < 3 ? 0 : 1][i % 3].toFixed(6))); });
    }
    undo.disabled = at <= 0;
    redo.disabled = at >= history.length - 1;
    preview.setTable(editedTable(table, edited));
  }

  function set(next: Handles, done: boolean): void {
    state = copy(next);
    if (done) {
      history.splice(at + 1);
      history.push(copy(state));
      if (history.length > HISTORY) history.shift();
      at = history.length - 1;
      askServer();
    }
    draw();
  }

  function step(by: number): void {
    const to = at + by;
    if (to < 0 || to >= history.length) return;
    at = to;
    state = copy(history[at]);
    draw();
    askServer();
  }

  const keys = (event: KeyboardEvent) => {
    if (!(event.ctrlKey || event.metaKey) || (event.target as Element)?.closest?.("input, textarea")) return;
    const key = event.key.toLowerCase();
    if (key === "z" && !event.shiftKey) step(-1);
    else if ((key === "z" && event.shiftKey) || key === "y") step(1);
    else return;
    event.preventDefault();
  };
  document.addEventListener("keydown", keys);
  set(state, true);
  askServer(0);  // the first answer at once
  void searchFlakes().catch(() => {});
  return () => {
    document.removeEventListener("keydown", keys);
    window.clearTimeout(timer);
    preview.dispose();
  };
}

/** /editor: choose a fitted material to recolour. */
export async function editorIndexPage(root: HTMLElement, _params: Params, query: URLSearchParams): Promise<void> {
  const q = h("input", { id: "editor-search", type: "search", placeholder: "name or notes", value: query.get("q"),
                         "aria-label": "search materials" });
  const form = h("form", { class: "filters", role: "search" }, q, h("button", { type: "submit" }, "Search"));
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    navigate(`/editor${q.value.trim() ? `?q=${encodeURIComponent(q.value.trim())}` : ""}`);
  });
  const list = h("div", { id: "editor-materials" }, h("p", { class: "hint" }, "Loading..."));
  root.append(h("h1", {}, "Colour editor"), h("p", { class: "hint" }, "Recolour a fitted paint on the colour "
    + "triangle, combine it with another paint's flakes and save the result as a variant. Choose a material:"),
    form, list);
  try {
    const page = await get<MaterialPage>("/materials", { q: query.get("q"), limit: 100 });
    const fitted = page.items.filter((m) => m.latest_version !== null);
    list.replaceChildren(fitted.length ? htmlTable(["Material", "Model", ""], fitted.map((m) => [m.name,
      `v${m.latest_version}`, link(`/materials/${m.id}/edit`, "Edit colours")]), { id: "editor-material-table" })
      : notice("info", "No fitted material matches."));
  } catch (error) {
    list.replaceChildren(notice("error", describe(error, "cannot list materials")));
  }
}
