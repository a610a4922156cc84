"""The layer contracts of pyproject.toml (import-linter): the tree keeps them, and a copy of the tree with one
import reversed breaks them, naming the import."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("paintlab", "carpaint", "rig_driver", "store", "workers", "server")
LINT_IMPORTS = str(Path(sys.executable).with_name("lint-imports"))


def lint(tree: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` with the project's contracts on the packages under ``tree``."""
    return subprocess.run([LINT_IMPORTS, "--no-cache", "--no-logo", str(ROOT / "pyproject.toml")], cwd=tree,
                          env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True, timeout=120)


@pytest.fixture
def tree(tmp_path) -> Path:
    """A copy of the packages (sources only), imported from there instead of the checkout."""
    for name in PACKAGES:
        shutil.copytree(ROOT / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def append(path: Path, line: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}\n", encoding="utf-8")


def test_the_tree_keeps_its_contracts():
    result = lint(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


def test_the_store_importing_the_api_breaks_the_layers(tree):
    assert lint(tree).returncode == 0  # the copy is as good as the tree
    append(tree / "store" / "events.py", "from server import app  # reversed")
    result = lint(tree)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "each imports only the ones below it BROKEN" in result.stdout
    assert "store.events -> server.app" in result.stdout


def test_a_framework_in_the_science_breaks_its_contract(tree):
    append(tree / "carpaint" / "bundle.py", "import sqlalchemy  # reversed")
    result = lint(tree)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "imports no framework and no part of the app BROKEN" in result.stdout
    assert "carpaint.bundle -> sqlalchemy" in result.stdout


def test_a_library_importing_the_entry_point_breaks_its_contract(tree):
    append(tree / "workers" / "files.py", "from paintlab import cli  # reversed")
    result = lint(tree)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "nothing imports paintlab (the app's entry point and demo) BROKEN" in result.stdout
    assert "workers.files -> paintlab.cli" in result.stdout
