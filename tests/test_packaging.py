"""A plain ``pip install .`` (no extras, as the Dockerfile installs) has everything the library
imports: every third-party module that a library module imports at its top comes from a runtime
dependency of pyproject.toml or from what those pull in, never only from the ``test`` or
``bench`` extra. (Checked by hand as well, 2026-12-22: a fresh venv, ``pip install .``, then
``paintlab demo --help`` and ``import paintlab.demo, rig_driver.daemon, rig_driver.sim.server``.)"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ("carpaint", "rig_driver", "store", "workers", "server", "paintlab")


def _name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def runtime_distributions() -> set[str]:
    """The runtime dependencies and, transitively, what they require without an extra."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    found, todo = set(), [_name(r) for r in declared]
    while todo:
        name = todo.pop()
        if name in found:
            continue
        found.add(name)
        try:
            requires = metadata.requires(name) or []
        except metadata.PackageNotFoundError:
            continue
        todo.extend(_name(r) for r in requires if "extra ==" not in r)
    return found


def module_level_imports(tree: ast.Module) -> set[str]:
    """Top-level module names imported at module level (inside module-level if/try too, but not
    under ``if TYPE_CHECKING``); function bodies are the optional backends' business."""
    names: set[str] = set()

    def visit(statements):
        for node in statements:
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
            elif isinstance(node, ast.If):
                if not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
                for handler in node.handlers:
                    visit(handler.body)
                visit(node.orelse)
                visit(node.finalbody)

    visit(tree.body)
    return names


def test_every_module_level_import_of_the_library_is_a_runtime_dependency():
    runtime = runtime_distributions()
    providers = metadata.packages_distributions()
    missing = []
    for package in LIBRARY:
        for path in sorted((ROOT / package).rglob("*.py")):
            for module in sorted(module_level_imports(ast.parse(path.read_text(), str(path)))):
                if module in sys.stdlib_module_names or module in LIBRARY or module == "__future__":
                    continue
                dists = {d.lower().replace("_", "-") for d in providers.get(module, [])} or {_name(module)}
                # (a compiled top-level module, such as OpenEXR's, is not in packages_distributions: its name)
                if not dists & runtime:
                    missing.append(f"{path.relative_to(ROOT)}: {module} (from {sorted(dists) or 'nothing installed'})")
    assert not missing, "imported at module level but not a runtime dependency:\n" + "\n".join(missing)


def test_the_check_sees_a_test_only_import():
    tree = ast.parse("import numpy\nif TYPE_CHECKING:\n    import hypothesis\ntry:\n    import playwright\n"
                     "except ImportError:\n    pass\ndef f():\n    import mitsuba\n")
    assert module_level_imports(tree) == {"numpy", "playwright"}
    runtime = runtime_distributions()
    assert "numpy" in runtime and "starlette" in runtime  # declared, and pulled in by fastapi
    assert "playwright" not in runtime and "hypothesis" not in runtime  # the test extra only
