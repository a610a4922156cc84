"""FIT.json's one schema (store/fit_file.py): the example is a real fit that the schema takes and carpaint
evaluates, the OpenAPI schema carries it, and a file that breaks it is refused with the field named."""

from __future__ import annotations

import copy
import json

import jsonschema_rs  # schemathesis's JSON Schema validator
import numpy as np
import pytest

from carpaint.fit import FitResult
from server.openapi_dump import openapi_schema
from store.fit_file import EXAMPLE, FitFile, check_fit, fit_schema, load_fit, save_fit


def test_the_example_is_a_real_fit_that_the_schema_takes_and_carpaint_evaluates():
    fit = check_fit(EXAMPLE)
    assert fit.success and fit.brdf is not None and fit.lobe_count == len(fit.brdf.lobes)
    result = FitResult.from_json(EXAMPLE)
    wi = np.array([[0.0, 0.3, 0.954]]) / np.linalg.norm([0.0, 0.3, 0.954])
    wo = np.array([[0.0, -0.3, 0.954]]) / np.linalg.norm([0.0, -0.3, 0.954])
    rgb = result.f_hom(wi, wo)
    assert rgb.shape == (1, 3) and np.all(np.isfinite(rgb)) and np.all(rgb > 0)
    assert result.to_json() == EXAMPLE  # the file is what the fit writes, field for field


def test_the_api_schema_carries_fit_file_and_the_true_example():
    schema = openapi_schema()
    components = schema["components"]["schemas"]
    assert components["FitFile"]["required"] == list(FitFile.model_fields)
    create = components["FittedModelCreate"]
    assert {"$ref": "#/components/schemas/FitFile"} in create["properties"]["parameters"]["anyOf"]
    assert create["examples"][0]["parameters"] == EXAMPLE
    validator = jsonschema_rs.validator_for(fit_schema())
    validator.validate(EXAMPLE)  # the example against the JSON Schema itself, not only the pydantic model
    assert not validator.is_valid({**EXAMPLE, "brdf": {"kd": 0.1}})


@pytest.mark.parametrize(("change", "named"), [
    (lambda d: d.pop("brdf"), "brdf: Field required"),
    (lambda d: d["brdf"]["lobes"][0].pop("F0"), "brdf.lobes.0.F0: Field required"),
    (lambda d: d["colour_table"].update(kind="polar"), "colour_table"),
    (lambda d: d.update(version=2), "version"),
    (lambda d: d.update(extra=1), "extra: Extra inputs are not permitted"),
], ids=["no-brdf", "lobe-without-F0", "unknown-colour-table", "version-2", "extra-field"])
def test_a_file_that_breaks_the_schema_is_refused_with_the_field_named(tmp_path, change, named):
    data = copy.deepcopy(EXAMPLE)
    change(data)
    with pytest.raises(ValueError, match="malformed fit") as refused:
        check_fit(data)
    assert named in str(refused.value)
    path = tmp_path / "FIT.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=f"{path}: malformed fit"):
        load_fit(path)


def test_save_and_load_go_through_the_schema(tmp_path):
    path = tmp_path / "FIT.json"
    save_fit(FitResult.from_json(EXAMPLE), path)
    assert load_fit(path).to_json() == EXAMPLE
    with pytest.raises(ValueError, match="not a paintlab fit"):
        check_fit({"kd": [0.05, 0.05, 0.06]})
