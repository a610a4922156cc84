"""The designers' colour editor (/materials/:id/edit): the colour triangle's crosses, control points dragged with
the mouse and moved with the keys, a typed matrix, undo and redo, the gamut warning, the server's Delta E, the
live WebGL2 preview (SwiftShader), flakes from another paint, saving a variant and finding it through the API,
the variants on the material page, and a viewer who can look but not save.

The models are the session's real fits (tests/web/conftest.py: the pearl fitted with one lobe, whose colour table
draws a figure along theta_h, and a silver metallic). The browser's map (web/src/recolour.ts) is checked against
carpaint.recolour, the server's, to 1e-6.
"""

from __future__ import annotations

import base64
import json
import time

import cv2
import numpy as np
import pytest
from browser_harness import Server, console_errors
from test_dashboard import sign_in_with_key

from carpaint import colour_table, recolour

pytestmark = pytest.mark.timeout(300)
AGREEMENT = 1e-6


@pytest.fixture(scope="module")
def materials(server: Server, one_lobe_pearl, silver_fit) -> dict[str, int]:
    ids = {}
    for name, fit in (("Editor pearl", one_lobe_pearl), ("Editor silver", silver_fit)):
        status, body = server.api("POST", "/materials", {"name": name, "paint_code": name[-4:].upper()})
        assert status == 201, body
        ids[name] = body["id"]
        assert fit.success, fit.fit_json["message"]
        status, model = server.api("POST", f"/materials/{body['id']}/models", fit.model_body)
        assert status == 201, model
    return ids


@pytest.fixture(scope="module")
def designer(server: Server) -> str:
    return server.key("dora", "designer")


@pytest.fixture(scope="module")
def viewer(server: Server) -> str:
    return server.key("vic", "viewer")


def fitted_table(fit) -> colour_table.ColourTable:
    return colour_table.from_json(fit.fit_json["colour_table"])


def canvas_pixels(page) -> np.ndarray:
    """The preview canvas as an RGB array (it keeps its drawing buffer)."""
    url = page.eval_on_selector("#preview-canvas", "c => c.toDataURL('image/png')")
    png = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), dtype=np.uint8)
    return cv2.imdecode(png, cv2.IMREAD_COLOR)[..., ::-1].astype(float)


def crosses(page) -> list[str]:
    return page.eval_on_selector_all("#editor-triangle .cross", "els => els.map(e => e.getAttribute('d'))")


def page_state(page) -> tuple[np.ndarray, np.ndarray]:
    """The browser's edited entries and matrix (the editor writes them on its triangle)."""
    edited = page.get_attribute("#editor-triangle", "data-edited")
    matrix = page.get_attribute("#editor-triangle", "data-matrix")
    return np.asarray(json.loads(edited)), np.asarray(json.loads(matrix))


def open_editor(page, server: Server, key: str, material_id: int) -> None:
    sign_in_with_key(page, server, key, f"/materials/{material_id}")
    page.click("#variants a[href*='/edit']")
    page.wait_for_selector("#editor-triangle .cross")
    page.wait_for_function("() => Number(document.querySelector('#preview-canvas')?.dataset.frames) > 0")
    page.wait_for_selector("#delta-e-table")


def drag(page, selector: str, dx: float, dy: float) -> None:
    box = page.locator(selector).bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    for k in range(1, 9):
        page.mouse.move(x + dx * k / 8, y + dy * k / 8)
    page.mouse.up()


def check_against_carpaint(edited: np.ndarray, matrix: np.ndarray, table) -> None:
    reference = recolour.recolour_table(table, matrix).table.values.reshape(-1, 3)
    np.testing.assert_allclose(edited, reference, atol=AGREEMENT, rtol=0)


def test_drag_a_control_point_see_it_live_and_save_the_variant(page, server, materials, designer, one_lobe_pearl):
    errors = console_errors(page)
    pearl, silver = materials["Editor pearl"], materials["Editor silver"]
    open_editor(page, server, designer, pearl)
    table = fitted_table(one_lobe_pearl)
    assert len(crosses(page)) == table.values.reshape(-1, 3).shape[0]
    before_crosses, before_pixels = crosses(page), canvas_pixels(page)
    frames = int(page.get_attribute("#preview-canvas", "data-frames"))
    drag(page, "#editor-triangle .handle.target[data-index='0']", 60, -30)
    page.wait_for_function(f"() => Number(document.querySelector('#preview-canvas').dataset.frames) > {frames}")
    after_crosses, after_pixels = crosses(page), canvas_pixels(page)
    moved = sum(a != b for a, b in zip(before_crosses, after_crosses, strict=True))
    assert moved == len(before_crosses)  # an affine map that is not the identity moves every entry
    changed = np.abs(after_pixels - before_pixels).max(axis=-1) > 8
    assert changed.mean() > 0.05, f"only {changed.mean():.1%} of the preview's pixels changed"
    edited, matrix = page_state(page)
    assert np.abs(matrix - recolour.IDENTITY).max() > 1e-3
    check_against_carpaint(edited, matrix, table)  # the browser's map is carpaint's to 1e-6
    # the server's Delta E of the same map (debounced): non-zero at every angle
    page.wait_for_function("m => { const d = document.querySelector('#delta-e')?.dataset.matrix; "
                           "return !!d && JSON.stringify(JSON.parse(d)) === JSON.stringify(m); }",
                           arg=matrix.tolist(), timeout=10_000)
    deltas = page.locator("#delta-e-table tbody td:nth-child(2)").all_inner_texts()
    assert len(deltas) == 3 and all(float(d) > 0 for d in deltas)
    # the flakes of the silver, chosen from the material search
    page.fill("#flakes-search", "silver")
    page.wait_for_selector(f"#flakes-from option[value='{silver}:1']", state="attached")
    page.select_option("#flakes-from", f"{silver}:1")
    page.fill("#variant-name", "Pearl, shifted")
    page.click("#save-variant")
    page.wait_for_selector("#save-result[data-variant-id]")
    variant_id = page.get_attribute("#save-result", "data-variant-id")
    status, variant = server.api("GET", f"/variants/{variant_id}")
    assert status == 200 and variant["name"] == "Pearl, shifted"
    assert variant["flakes_from"] == {"material_id": silver, "version": 1}
    stored = variant["edit"]["chromaticity_map"]
    np.testing.assert_allclose(stored["matrix"], matrix, atol=AGREEMENT)  # the server solved the same points
    assert len(stored["control_points"]) == 3
    np.testing.assert_allclose(np.asarray(variant["result"]["colour_table"]["chi"]).reshape(-1, 3), edited,
                               atol=AGREEMENT)
    assert variant["result"]["out_of_gamut_entries"] == int(page.get_attribute("#gamut-warning", "data-count"))
    assert [float(d) for d in deltas] == pytest.approx([d["delta_e_2000"] for d in variant["result"]["delta_e"]],
                                                       rel=5e-3)  # shown to three figures
    # the material page lists it; it opens in the editor with its points
    page.click("#save-result a")
    page.wait_for_selector(f"#variant-table button[data-variant='{variant_id}']")
    row = page.locator("#variant-table tbody tr", has_text="Pearl, shifted")
    assert "Editor silver" in row.inner_text() or f"material {silver}" in row.inner_text()
    page.select_option("#variant-a", variant_id)
    page.select_option("#variant-b", "")  # the fitted model
    page.click("#variant-compare-form button")
    page.wait_for_selector("#plot-variant-triangle")
    compared = page.locator("#variant-compare-table tbody tr").all_inner_texts()
    assert [line.split("\t")[1:] for line in compared] == [[f"{d['delta_e_2000']:.3g}", "0"]
                                                           for d in variant["result"]["delta_e"]]
    assert page.locator("#plot-variant-triangle .chi-points").count() == 2
    row.locator("a", has_text="Open").click()
    page.wait_for_selector("#editor-triangle .cross")
    reopened = page_state(page)[1]
    np.testing.assert_allclose(reopened, matrix, atol=1e-9)
    assert page.input_value("#flakes-from") == f"{silver}:1"
    assert errors == []


def test_typed_matrix_keyboard_moves_undo_and_redo(page, server, materials, designer, one_lobe_pearl):
    errors = console_errors(page)
    open_editor(page, server, designer, materials["Editor pearl"])
    table = fitted_table(one_lobe_pearl)
    before = crosses(page)
    typed = [[0.9, 0.1, 0.04], [0.05, 1.05, -0.03]]
    for name, value in zip("abcdef", [v for row in typed for v in row], strict=True):
        page.fill(f"#m-{name}", str(value))
    page.press("#m-f", "Enter")
    page.wait_for_function("() => !document.querySelector('#editor-triangle').dataset.matrix.startsWith('[[1,0,0]')")
    edited, matrix = page_state(page)
    np.testing.assert_allclose(matrix, typed, atol=1e-9)
    check_against_carpaint(edited, matrix, table)
    assert crosses(page) != before
    # a control point moved with the arrow keys
    page.focus("#editor-triangle .handle.target[data-index='1']")
    for _ in range(3):
        page.keyboard.press("Shift+ArrowRight")
    _, keyed = page_state(page)
    assert np.abs(keyed - matrix).max() > 1e-4
    # undo the three moves, then the typed matrix; redo all four
    page.focus("#undo")
    for _ in range(3):
        page.click("#undo")
    np.testing.assert_allclose(page_state(page)[1], typed, atol=1e-9)
    page.keyboard.press("Control+z")
    np.testing.assert_allclose(page_state(page)[1], recolour.IDENTITY, atol=1e-12)
    assert crosses(page) == before and page.is_disabled("#undo")
    for _ in range(3):
        page.click("#redo")
    page.keyboard.press("Control+y")
    np.testing.assert_allclose(page_state(page)[1], keyed, atol=1e-12)
    assert page.is_disabled("#redo")
    # a map far to the red: entries leave the triangle, are brought back and counted
    for name, value in zip("abcdef", [1, 0, 0.5, 0, 1, 0], strict=True):
        page.fill(f"#m-{name}", str(value))
    page.press("#m-f", "Enter")
    warning = page.locator("#gamut-warning")
    warning.wait_for(state="visible")
    count = int(warning.get_attribute("data-count"))
    assert count > 0 and f"{count} entr" in warning.inner_text() and "brought into gamut" in warning.inner_text()
    edited, matrix = page_state(page)
    check_against_carpaint(edited, matrix, table)
    assert recolour.recolour_table(table, matrix).out_of_gamut == count
    assert page.locator("#editor-triangle .cross.out-of-gamut").count() == count
    assert errors == []


def test_more_points_are_solved_in_least_squares_as_the_server_does(page, server, materials, designer,
                                                                     one_lobe_pearl):
    errors = console_errors(page)
    pearl = materials["Editor pearl"]
    open_editor(page, server, designer, pearl)
    for _ in range(2):
        page.click("#add-point")
    assert page.locator("#editor-triangle .handle.target").count() == 5
    drag(page, "#editor-triangle .handle.target[data-index='3']", 50, 10)
    drag(page, "#editor-triangle .handle.target[data-index='4']", -20, -40)
    points = json.loads(page.get_attribute("#editor-triangle", "data-points"))
    edited, matrix = page_state(page)
    fit = recolour.solve_affine(points["sources"], points["targets"])
    assert fit.success and fit.residual_rms > 1e-4  # five points no affine map fits exactly
    np.testing.assert_allclose(matrix, fit.matrix, atol=AGREEMENT, rtol=0)
    assert "Least squares over 5 points" in page.inner_text("#solve-note")
    check_against_carpaint(edited, matrix, fitted_table(one_lobe_pearl))
    page.fill("#variant-name", "Five points")
    page.click("#save-variant")  # the server solves the points again and refuses a matrix off by over 1e-6
    page.wait_for_selector("#save-result[data-variant-id]")
    _, variant = server.api("GET", f"/variants/{page.get_attribute('#save-result', 'data-variant-id')}")
    assert len(variant["edit"]["chromaticity_map"]["control_points"]) == 5
    assert variant["flakes_from"] is None
    # deleted from the material page (after a confirmation); the fitted model stays
    page.on("dialog", lambda dialog: dialog.accept())
    page.click("#save-result a")
    page.click(f"#variant-table button[data-variant='{variant['id']}']")
    page.wait_for_selector(f"#variant-table button[data-variant='{variant['id']}']", state="detached")
    assert server.api("GET", f"/variants/{variant['id']}")[0] == 404
    assert server.api("GET", f"/materials/{pearl}/models/1")[0] == 200
    assert errors == []


def test_a_viewer_can_look_but_not_save(page, server, materials, viewer):
    errors = console_errors(page)
    pearl = materials["Editor pearl"]
    _, listed = server.api("GET", f"/materials/{pearl}/variants")
    open_editor(page, server, viewer, pearl)
    assert page.is_disabled("#save-variant")
    assert "variants:write" in page.inner_text("#save-hint")
    drag(page, "#editor-triangle .handle.target[data-index='2']", -40, 20)
    page.wait_for_function("() => document.querySelector('#delta-e')?.dataset.matrix?.startsWith('[[1,0,0]') "
                           "=== false")
    page.wait_for_selector("#delta-e-table")  # the preview's Delta E is a read
    page.locator("#save-variant").click(force=True)
    page.wait_for_timeout(300)
    assert server.api("GET", f"/materials/{pearl}/variants")[1]["total"] == listed["total"]
    page.goto(f"{server.url}/materials/{pearl}")
    page.wait_for_selector("#variant-list table, #variant-list p")
    assert page.locator(".delete-variant").count() == 0
    assert errors == []


def test_the_editor_is_in_the_navigation_and_loads_within_two_seconds(page, server, materials, designer,
                                                                      record_property):
    errors = console_errors(page)
    sign_in_with_key(page, server, designer, "/rigs")
    page.click("header nav a[href='/editor']")
    page.wait_for_selector("#editor-material-table")
    link = page.locator("#editor-material-table a[href$='/edit']", has_text="Edit colours").first
    assert link.count() == 1
    timings = []
    for _ in range(3):
        start = time.perf_counter()
        page.goto(f"{server.url}/materials/{materials['Editor pearl']}/edit")
        page.wait_for_selector("#editor-triangle .cross")
        page.wait_for_function("() => Number(document.querySelector('#preview-canvas')?.dataset.frames) > 0")
        page.wait_for_selector("#delta-e-table")
        timings.append(time.perf_counter() - start)
    record_property("editor_load_s", timings)
    print(f"colour editor: loaded with triangle, preview and Delta E in {', '.join(f'{t:.2f}' for t in timings)} s")
    assert min(timings) < 2.0, timings  # the UX requirement, on loopback
    page.keyboard.press("Tab")
    assert errors == []


def srgb_decode(encoded: np.ndarray) -> np.ndarray:
    return np.where(encoded <= 0.04045, encoded / 12.92, ((encoded + 0.055) / 1.055) ** 2.4)


def test_the_preview_agrees_with_the_offline_renderer_on_its_sphere(page, server, materials, designer,
                                                                    one_lobe_pearl):
    """The live preview's "offline preview's sphere" view against carpaint.render.integrator's image of the same
    scene (the sunny sky, no flakes, 64 samples a pixel), on the sphere's pixels (its edge and the few the
    preview's 8 bits clip left out): the mean
    radiance per channel within 5 %, the median pixel's luminance within 5 % (measured: ratios 0.979, 0.982,
    0.987 for R, G, B; median 1.8 %, 90th percentile 7.7 %). The preview lights the sky's
    part with 64 fixed directions and 32 per gloss lobe, the sun as a direction (the map's is a 0.5-degree disc
    spread over a node), and resamples the colour table on a 48 x 24 grid: they are not the same estimator."""
    from carpaint.fit.result import FitResult
    from carpaint.render import envmap, integrator
    from carpaint.render.bsdf import CarPaintBSDF
    from carpaint.render.scene import scene as scene_named

    errors = console_errors(page)
    scene = scene_named("sphere").with_resolution((128, 128))
    offline = integrator.render(scene, CarPaintBSDF.from_fit(FitResult.from_json(one_lobe_pearl.fit_json)),
                                envmap.environment("sunny"), spp=64, seed=3).image
    rows, cols = np.mgrid[0:128, 0:128]
    origin, direction = scene.camera.rays(rows.ravel(), cols.ravel(), np.full((128 * 128, 2), 0.5))
    inside = scene.shape.intersect(origin, direction).hit.reshape(128, 128)
    inside = cv2.erode(inside.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    exposure = 0.8 / float(np.percentile(offline[inside].max(axis=-1), 99.5))
    open_editor(page, server, designer, materials["Editor pearl"])
    frames = int(page.get_attribute("#preview-canvas", "data-frames"))
    page.select_option("#preview-view", "offline-sphere")
    page.fill("#exposure", f"{exposure:.6g}")
    page.dispatch_event("#exposure", "input")
    page.wait_for_function(f"() => Number(document.querySelector('#preview-canvas').dataset.frames) > {frames + 1}")
    pixels = canvas_pixels(page)
    live = srgb_decode(pixels / 255.0) / exposure
    assert live.shape == offline.shape
    clipped = inside & (pixels.max(axis=-1) >= 254)  # the sun's highlight, above the 99.5th percentile
    assert clipped.sum() < 0.02 * inside.sum()
    inside &= ~clipped
    ratio = live[inside].mean(axis=0) / offline[inside].mean(axis=0)
    luminance = np.array([0.2126, 0.7152, 0.0722])
    relative = np.abs(live[inside] @ luminance / (offline[inside] @ luminance) - 1)
    print(f"preview / offline on the sphere: mean radiance ratio {np.round(ratio, 3).tolist()}, median pixel "
          f"luminance error {np.median(relative):.1%}, 90th percentile {np.percentile(relative, 90):.1%} "
          f"({inside.sum()} pixels, {clipped.sum()} clipped left out)")
    np.testing.assert_allclose(ratio, 1.0, atol=0.05)
    assert np.median(relative) < 0.05
    assert errors == []


def test_a_variant_with_its_own_table_is_recoloured_from_that_table(page, server, materials, designer,
                                                                    one_lobe_pearl):
    errors = console_errors(page)
    pearl = materials["Editor pearl"]
    own = recolour.recolour_table(fitted_table(one_lobe_pearl), [[0.8, 0.0, 0.08], [0.0, 0.8, 0.05]]).table
    status, variant = server.api("POST", f"/materials/{pearl}/variants", {
        "name": "Own table", "edit": {"colour_table": own.to_json()}}, key=designer)
    assert status == 201, variant
    sign_in_with_key(page, server, designer, f"/materials/{pearl}/edit?variant={variant['id']}")
    page.wait_for_selector("#editor-triangle .cross")
    assert "its own edited colour table" in page.inner_text("main")
    edited, matrix = page_state(page)
    np.testing.assert_allclose(matrix, recolour.IDENTITY, atol=1e-12)
    np.testing.assert_allclose(edited, own.values.reshape(-1, 3), atol=AGREEMENT)
    drag(page, "#editor-triangle .handle.target[data-index='0']", 30, 0)
    edited, matrix = page_state(page)
    check_against_carpaint(edited, matrix, own)
    page.fill("#variant-name", "Own table, moved")
    page.click("#save-variant")
    page.wait_for_selector("#save-result[data-variant-id]")
    _, saved = server.api("GET", f"/variants/{page.get_attribute('#save-result', 'data-variant-id')}")
    assert saved["edit"]["colour_table"] == own.to_json()
    np.testing.assert_allclose(np.asarray(saved["result"]["colour_table"]["chi"]).reshape(-1, 3), edited,
                               atol=AGREEMENT)
    assert errors == []
