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


def test_the_copy_of_the_tree_keeps_its_contracts(tree):
    assert lint(tree).returncode == 0  # so a broken contract below is the reversed import's doing


@pytest.mark.parametrize(("module", "line", "contract", "named"), [
    ("store/events.py", "from server import app", "each imports only the ones below it", "store.events -> server.app"),
    ("carpaint/bundle.py", "import sqlalchemy", "imports no framework and no part of the app",
     "carpaint.bundle -> sqlalchemy"),
    ("workers/files.py", "from paintlab import cli", "nothing imports paintlab (the app's entry point and demo)",
     "workers.files -> paintlab.cli"),
], ids=["store-imports-the-api", "framework-in-the-science", "library-imports-the-entry-point"])
def test_a_reversed_import_breaks_its_contract_and_is_named(tree, module, line, contract, named):
    append(tree / module, f"{line}  # reversed")
    result = lint(tree)
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"{contract} BROKEN" in result.stdout
    assert named in result.stdout
