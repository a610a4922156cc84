"""The dashboard's f_CT (web/src/plots/model.ts), compiled and run by Node.js, against carpaint.brdf's."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from carpaint.brdf import CookTorrance

WEB = Path(__file__).resolve().parents[2] / "web"
TSC = WEB / "node_modules" / ".bin" / "tsc"

EVALUATE = """
import { cookTorrance } from "./model.mjs";
const cases = JSON.parse(process.argv[2]);
console.log(JSON.stringify(cases.map(([brdf, th, td]) => cookTorrance(brdf, th, td))));
"""


@pytest.fixture(scope="module")
def compiled(tmp_path_factory) -> Path:
    if shutil.which("node") is None or not TSC.is_file():
        message = "needs Node.js and web/node_modules (scripts/setup.sh)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    out = tmp_path_factory.mktemp("model-js")
    subprocess.run([str(TSC), str(WEB / "src" / "plots" / "model.ts"), "--outDir", str(out), "--target", "es2022",
                    "--module", "es2022", "--skipLibCheck"], check=True, capture_output=True, timeout=120)
    # tsc keeps the sources' tree under outDir (model.ts imports the API's types: plots/model.js beside api.js)
    next(out.rglob("model.js")).rename(out / "model.mjs")
    (out / "evaluate.mjs").write_text(EVALUATE)
    return out


def test_typescript_cook_torrance_equals_carpaint(compiled):
    rng = np.random.default_rng(5)
    cases, expected = [], []
    for _ in range(40):
        lobes = [{"ks": float(rng.uniform(0, 2)), "m": float(rng.uniform(0.02, 0.8)), "F0": float(rng.uniform(0, 1))}
                 for _ in range(int(rng.integers(1, 4)))]
        brdf = {"kd": float(rng.uniform(0, 0.5)), "lobes": lobes}
        reference = CookTorrance.from_json(brdf)
        for theta_h, theta_d in rng.uniform([0, 0], [np.pi / 2, np.pi / 2], size=(10, 2)):
            a, b = theta_h + theta_d, theta_h - theta_d  # wi and wo either side of h, in the plane of incidence
            wi, wo = np.array([np.sin(a), 0, np.cos(a)]), np.array([np.sin(b), 0, np.cos(b)])
            cases.append([brdf, float(theta_h), float(theta_d)])
            expected.append(float(reference(wi, wo)))
    done = subprocess.run(["node", str(compiled / "evaluate.mjs"), json.dumps(cases)], capture_output=True, text=True,
                          timeout=60, check=True)
    values = np.array(json.loads(done.stdout))
    expected = np.array(expected)
    assert (expected == 0).sum() > 10 and (expected > 0).sum() > 100  # both sides of the horizon were tried
    np.testing.assert_allclose(values, expected, rtol=1e-10, atol=1e-300)
