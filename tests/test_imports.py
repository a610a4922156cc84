"""The layer contracts of pyproject.toml (import-linter): the tree keeps them, and a copy of the tree with one
import reversed breaks them, naming the import. The library imports the project's modules at module top (a
function-level one only with a ``# lazy: <why>`` comment on its line; every package, ``paintlab`` and its demo
included), and ``paintlab``'s root parser, ``paintlab --help`` and ``paintlab demo --help`` load neither the
server nor the queue."""

from __future__ import annotations

import argparse
import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("paintlab", "carpaint", "rig_driver", "store", "workers", "server")
LAZY = "# lazy:"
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


def function_level_imports(source: str, where: str = "<source>") -> list[str]:
    """``where:line: statement`` for each import of a project module inside a function of ``source``, unless
    its line says why (``# lazy: ...``)."""
    lines = source.splitlines()
    found = set()
    for function in ast.walk(ast.parse(source)):
        if not isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        for node in ast.walk(function):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = ["." if node.level else node.module or ""]
            else:
                continue
            line = lines[node.lineno - 1]
            if LAZY not in line and any(n == "." or n.split(".")[0] in PACKAGES for n in names):
                found.add((node.lineno, f"{where}:{node.lineno}: {line.strip()}"))
    return [text for _, text in sorted(found)]


def test_the_finder_finds_a_function_level_import_and_honours_its_reason():
    source = ("import store.db\n\ndef f():\n    import json\n    from store import db\n"
              "    from . import sibling\n    from server.app import create_app  # lazy: an optional backend\n")
    assert function_level_imports(source) == ["<source>:5: from store import db", "<source>:6: from . import sibling"]


def test_the_library_imports_project_modules_at_module_top():
    found = [hit for package in PACKAGES for path in sorted((ROOT / package).rglob("*.py"))
             for hit in function_level_imports(path.read_text(encoding="utf-8"), str(path.relative_to(ROOT)))]
    assert not found, "function-level imports of project modules (move them to the top, or say why with " \
                      f"'{LAZY} ...' on the line):\n" + "\n".join(found)


def test_the_root_parser_loads_neither_the_server_nor_the_queue_and_every_handler_resolves():
    from paintlab.cli import build_parser, load_handler

    heavy = ("fastapi", "sqlalchemy", "redis", "httpx", "server.app", "workers.worker", "paintlab.demo_lab")
    for argv in ([], ["--help"], ["demo", "--help"]):
        probe = ("import contextlib, io, sys\nfrom paintlab.cli import build_parser\nparser = build_parser()\n"
                 f"with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):\n"
                 f"    parser.parse_args({argv!r})\n"
                 f"print(' '.join(m for m in {heavy!r} if m in sys.modules))")
        result = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert result.stdout.strip() == "", argv

    def handlers(parser):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    if "run" in sub._defaults:
                        yield sub.prog, sub._defaults["run"]
                    yield from handlers(sub)

    found = dict(handlers(build_parser()))
    assert {"paintlab serve", "paintlab db upgrade", "paintlab worker", "paintlab reprocess", "paintlab fit",
            "paintlab demo"} <= set(found)
    for prog, run in found.items():
        assert callable(load_handler(run)), prog
