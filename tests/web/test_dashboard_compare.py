"""Comparison and pictures: two fitted models side by side (two versions of a material, or two materials), the
colour triangle zoomed to a silver paint's chromaticities with an inset of the whole triangle, and each material's
colour swatch in the list.

The models are real fits of rendered bundles (green-blue pearl with the automatic lobe count and re-fitted with one
lobe, a silver metallic), stored through the API as the pipeline stores them: about 20 s of rendering and fitting;
the previews of two versions are made by a real worker (pipeline.compress, pipeline.preview): about 60 s more.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from browser_harness import Fitted, Server, compress_and_preview, console_errors
from test_dashboard import sign_in_with_key

from carpaint.difference import difference_bundle
from carpaint.fit.result import FitResult
from carpaint.multiangle import radiance_factors

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def viewer(server: Server) -> str:
    return server.key("vera", "viewer")


@pytest.fixture(scope="module")
def materials(server: Server, pearl_fit, one_lobe_pearl, silver_fit) -> dict[str, int]:
    """A pearl with two versions (v1 automatic K, v2 one lobe) and a silver metallic with one."""
    ids = {}
    for name, fits in (("Pearl panel", (pearl_fit, one_lobe_pearl)), ("Silver panel", (silver_fit,)),
                       ("Unfitted panel", ())):
        status, body = server.api("POST", "/materials", {"name": name, "paint_code": name[:2].upper()})
        assert status == 201, body
        ids[name] = body["id"]
        for fit in fits:
            assert fit.success, fit.fit_json["message"]
            status, model = server.api("POST", f"/materials/{body['id']}/models", fit.model_body)
            assert status == 201, model
    return ids


@pytest.fixture
def console(page) -> list[str]:
    return console_errors(page)


def rows(page, table: str) -> dict[str, list[str]]:
    """A comparison table as {label: [A, B]}."""
    out = {}
    for row in page.locator(f"#{table} tbody tr").all():
        cells = row.locator("td").all_inner_texts()
        out[cells[0]] = cells[1:]
    return out


def point_spread(page, selector: str) -> tuple[float, float]:
    """The width and height (SVG units) of the box around the markers under ``selector``."""
    return tuple(page.eval_on_selector_all(selector, """marks => {
        const xy = marks.map((m) => m.tagName === 'circle' ? [+m.getAttribute('cx'), +m.getAttribute('cy')]
            : [+m.getAttribute('x') + +m.getAttribute('width') / 2,
               +m.getAttribute('y') + +m.getAttribute('height') / 2]);
        const xs = xy.map((p) => p[0]), ys = xy.map((p) => p[1]);
        return [Math.max(...xs) - Math.min(...xs), Math.max(...ys) - Math.min(...ys)];
    }"""))


def chi_count(fit: Fitted) -> int:
    table = fit.fit_json["colour_table"]
    return sum(len(row) for row in table["chi"]) if table["kind"] == "half-diff" else len(table["chi"])


def test_comparison_of_two_versions_renders_both(page, server: Server, viewer, materials, pearl_fit,
                                                 one_lobe_pearl, console):
    pearl = materials["Pearl panel"]
    sign_in_with_key(page, server, viewer, f"/materials/{pearl}")
    page.wait_for_selector("#compare-form")
    page.wait_for_selector(f"#compare-with option[value='{materials['Silver panel']}:1']", state="attached")
    page.select_option("#compare-with", f"{pearl}:1")
    page.click("#compare-form button")
    page.wait_for_selector("#compare-parameters")
    assert page.url.endswith(f"/compare?a={pearl}:2&b={pearl}:1")
    assert page.title() == "Compare Pearl panel v2 with Pearl panel v1 - paintlab"

    a, b = one_lobe_pearl.fit_json, pearl_fit.fit_json  # A: the shown (newest) version, B: the one picked
    assert len(a["brdf"]["lobes"]) == 1 and len(b["brdf"]["lobes"]) == 2
    parameters = rows(page, "compare-parameters")
    assert parameters["Lobes (K)"] == ["1", "2"]
    # Four significant digits (the page keeps a trailing zero: 0.05020)
    assert [float(v) for v in parameters["kd"]] == [float(f"{a['brdf']['kd']:.4g}"), float(f"{b['brdf']['kd']:.4g}")]
    assert parameters["lobe 2 m"][0] == "-"
    assert float(parameters["lobe 2 m"][1]) == float(f"{b['brdf']['lobes'][1]['m']:.4g}")
    errors = rows(page, "compare-errors")
    for k, value in b["lobe_errors"].items():
        assert errors[f"held-out error, K = {k}"][1] == f"{100 * value:.2f}%"
    assert errors["held-out error, K = 1"][0] == f"{100 * a['lobe_errors']['1']:.2f}%"

    # the curves overlaid: three theta_d per side, the two models' curves differ
    curves = {side: page.eval_on_selector_all(f"#plot-compare-curves path.side-{side}",
                                              "paths => paths.map((p) => p.getAttribute('d'))") for side in "ab"}
    assert len(curves["a"]) == 3 and len(curves["b"]) == 3 and set(curves["a"]).isdisjoint(curves["b"])
    legend = page.text_content("#plot-compare-curves")
    assert "A: Pearl panel v2" in legend and "B: Pearl panel v1" in legend
    # both colour tables on one triangle: circles for A, squares for B, every chi node of each
    assert page.locator("#plot-compare-triangle g.chi-points[data-series='0'] circle").count() == chi_count(
        one_lobe_pearl)
    assert page.locator("#plot-compare-triangle g.chi-points[data-series='1'] rect").count() == chi_count(pearl_fit)
    assert "No preview of A (Pearl panel v2) nor of B (Pearl panel v1)" in page.inner_text("#compare-previews")

    page.click("#compare-head a:text('Swap')")
    page.wait_for_function("() => document.title === 'Compare Pearl panel v1 with Pearl panel v2 - paintlab'")
    assert rows(page, "compare-parameters")["Lobes (K)"] == ["2", "1"]
    page.click("#compare-models a:text('Pearl panel v2')")  # back to the material at that version
    page.wait_for_selector("#quality")
    assert "version 2 of 2" in page.inner_text("#material-head")
    assert not console, console


def test_comparison_of_two_materials_from_the_material_page(page, server: Server, viewer, materials, silver_fit,
                                                            console):
    silver, pearl = materials["Silver panel"], materials["Pearl panel"]
    sign_in_with_key(page, server, viewer, f"/materials/{silver}")
    page.wait_for_selector(f"#compare-with option[value='{pearl}:2']", state="attached")
    assert page.locator("#compare-with optgroup[label^='Versions'] option").count() == 0  # silver has one version
    page.select_option("#compare-with", f"{pearl}:2")
    page.click("#compare-form button")
    page.wait_for_selector("#plot-compare-triangle")
    assert page.title() == "Compare Silver panel v1 with Pearl panel v2 - paintlab"
    assert rows(page, "compare-models")["Paint code"] == ["SI", "PE"]
    assert rows(page, "compare-parameters")["kd"][0] == f"{silver_fit.fit_json['brdf']['kd']:.4g}"
    assert page.locator("#plot-compare-triangle g.chi-points").count() == 2
    assert not console, console


def test_a_compare_address_without_models_says_how_to_get_one(page, server: Server, viewer, materials, console):
    sign_in_with_key(page, server, viewer, "/compare?a=1")
    page.wait_for_selector(".notice.error")
    assert "Pick two models to compare" in page.inner_text(".notice.error")
    page.goto(f"{server.url}/compare?a={materials['Pearl panel']}:1&b={materials['Pearl panel']}:9")
    page.wait_for_selector(".notice.error")
    assert "cannot load the models" in page.inner_text(".notice.error")
    console[:] = [line for line in console if "/models/9" not in line]  # the 404 of the missing version, shown
    assert not console, console


def test_the_triangle_zooms_to_a_silver_paint_with_an_inset_of_the_whole(page, server: Server, viewer, materials,
                                                                        silver_fit, console):
    sign_in_with_key(page, server, viewer, f"/materials/{materials['Silver panel']}")
    page.wait_for_selector("#plot-triangle")
    chi = silver_fit.fit_json["colour_table"]["chi"]
    assert page.locator("#plot-triangle g.chi-points circle").count() == sum(len(row) for row in chi)
    zoom = float(page.get_attribute("#plot-triangle", "data-zoom"))
    assert zoom > 10, zoom  # silver's chromaticities lie within a few hundredths of white
    width, height = point_spread(page, "#plot-triangle g.chi-points circle")
    assert max(width, height) > 100, (width, height)  # spread over the plot, not one dot
    # the inset: the whole triangle, the points in it close together, the zoomed region marked
    assert page.locator("#plot-triangle g.inset polygon").count() == 1
    assert page.locator("#plot-triangle g.inset rect.zoom-region").count() == 1
    inset_width, inset_height = point_spread(page, "#plot-triangle g.inset circle")
    assert max(inset_width, inset_height) < 10
    assert "zoomed x" in page.text_content("#plot-triangle")
    assert not console, console


def test_the_materials_list_shows_each_latest_models_colour_swatch(page, server: Server, viewer, materials,
                                                                    one_lobe_pearl, silver_fit, console):
    status, listed = server.api("GET", "/materials?q=panel&limit=50")
    assert status == 200, listed
    swatches = {item["name"]: item["swatch"] for item in listed["items"]}
    assert swatches["Unfitted panel"] is None
    for name, fit in (("Pearl panel", one_lobe_pearl), ("Silver panel", silver_fit)):  # the latest version's
        assert [c["aspecular_deg"] for c in swatches[name]] == [15, 45, 110]
        expected = radiance_factors(FitResult.from_json(fit.fit_json).f_hom)
        np.testing.assert_allclose([c["radiance_factor"] for c in swatches[name]], expected, rtol=1e-5, atol=1e-6)
    assert server.api("GET", "/materials?q=panel&limit=50")[1]["items"] == listed["items"]  # the same from the cache

    sign_in_with_key(page, server, viewer, "/materials?q=panel")
    page.wait_for_selector("#material-table")
    shown = {}
    for row in page.locator("#material-table tbody tr").all():
        name = row.locator("td").nth(0).inner_text()
        shown[name] = row.locator("td").nth(1).locator("svg.swatch rect").evaluate_all(
            "rects => rects.map((r) => [+r.dataset.aspecular, r.getAttribute('fill')])")
    assert shown["Unfitted panel"] == []
    for name in ("Pearl panel", "Silver panel"):
        assert shown[name] == [[c["aspecular_deg"], c["hex"]] for c in swatches[name]]
    rgb = [[int(code[i:i + 2], 16) for i in (1, 3, 5)] for _, code in shown["Silver panel"]]
    assert all(max(c) - min(c) <= 8 for c in rgb), rgb  # silver is grey at every angle
    assert sum(rgb[0]) > sum(rgb[1]) > sum(rgb[2]), rgb  # bright near specular, dark at the flop
    pearl = [[int(code[i:i + 2], 16) for i in (1, 3, 5)] for _, code in shown["Pearl panel"]]
    assert all(c[2] > c[0] for c in pearl), pearl  # green-blue, not grey
    label = page.locator("#material-table tbody tr", has_text="Silver panel").locator("svg.swatch")
    assert "near specular (15 deg)" in label.get_attribute("aria-label")
    assert not console, console


@pytest.fixture(scope="module")
def previewed_versions(server: Server, pearl_fit, one_lobe_pearl, make_bundle, tmp_path_factory) -> int:
    """A pearl whose two versions both went through the pipeline's last stages in a real worker (pipeline.compress
    of its difference BTF, then pipeline.preview: a sphere under the sunny and the overcast maps)."""
    status, material = server.api("POST", "/materials", {"name": "Previewed pearl"})
    assert status == 201, material
    bundle = make_bundle("green-blue-pearl", resolution=24)
    for i, fit in enumerate((pearl_fit, one_lobe_pearl)):
        status, model = server.api("POST", f"/materials/{material['id']}/models", fit.model_body)
        assert status == 201, model
        root = tmp_path_factory.mktemp(f"previewed-v{i + 1}")
        (root / "fit.json").write_text(json.dumps(fit.fit_json))
        difference_bundle(bundle, FitResult.from_json(fit.fit_json).f_hom, root / "difference")
        compress_and_preview(server, material["id"], model["id"], root / "fit.json", root / "difference")
    return material["id"]


def test_a_comparison_shows_the_previews_of_both_side_by_side(page, server: Server, viewer, previewed_versions,
                                                              console):
    material = previewed_versions
    sign_in_with_key(page, server, viewer, f"/compare?a={material}:1&b={material}:2")
    page.wait_for_selector("#compare-previews .preview-images")
    page.wait_for_function("""() => {
        const images = [...document.querySelectorAll('#compare-previews img')];
        return images.length === 4 && images.every((i) => i.complete && i.naturalWidth > 0);
    }""")
    rows = page.eval_on_selector_all("#compare-previews .preview-images", """rows => rows.map((r) => [
        r.dataset.environment, [...r.querySelectorAll('figure')].map((f) => [f.dataset.side,
        f.querySelector('img').dataset.environment, f.querySelector('img').naturalWidth])])""")
    assert sorted(rows) == [["overcast", [["A", "overcast", 128], ["B", "overcast", 128]]],
                            ["sunny", [["A", "sunny", 128], ["B", "sunny", 128]]]]
    assert "A: Previewed pearl v1, sunny" in page.inner_text("#compare-previews")
    assert "No preview" not in page.inner_text("#compare-previews")
    assert not console, console
