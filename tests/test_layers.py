"""The import structure docs/architecture.md draws: every project import (top-level or inside a function) points down the
layers; one spelling (mgwarp.x, siblings by a single dot); the kernels' insides stay inside. Read from the sources (AST)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# source folder -> installed package (pyproject's package-dir)
PACKAGES = {"mgwarp": "mgwarp", "kernels": "mgwarp.kernels", "tasks": "mgwarp.tasks", "cli": "mgwarp.cli", "configs": "mgwarp.configs"}

# Lowest first: a module may import its own layer and the layers below, never one above.
LAYERS = [
    ["mgwarp.io", "mgwarp.geometry", "mgwarp.device", "mgwarp.timing", "mgwarp.procs", "mgwarp.config", "mgwarp.configs"],
    ["mgwarp.kernels", "mgwarp.viz", "mgwarp.synthetic"],
    ["mgwarp.data.episode", "mgwarp.data.store", "mgwarp.data.fixture"],
    ["mgwarp.tasks"],
    ["mgwarp.data.dataset", "mgwarp.data"],
    ["mgwarp.render", "mgwarp.checkpoint", "mgwarp.runs", "mgwarp.pretrained"],
    ["mgwarp.models"],
    ["mgwarp.training", "mgwarp.evaluation"],  # side by side: neither imports the other (SIBLINGS)
    ["mgwarp.ablate"],
    ["mgwarp.cli"],
    ["mgwarp"],
]


def layer_of(module: str) -> int:
    best, at = -1, None
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best:
                best, at = len(n), i
    assert at is not None, f"{module}: in no layer of tests/test_layers.py (add it where it belongs)"
    return at


def sources():
    for folder, pkg in PACKAGES.items():
        for p in sorted((ROOT / folder).rglob("*.py")):
            rel = p.relative_to(ROOT / folder).with_suffix("")
            parts = [x for x in rel.parts if x != "__init__"]
            yield p, ".".join([pkg, *parts]), p.name == "__init__.py"


def imports(path: Path, module: str, is_pkg: bool):
    """(line, imported module, relative level) of every import of a project module in ``path``."""
    here = module.split(".") if is_pkg else module.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
                names = [f"{target}.{a.name}" for a in node.names] if not node.module else [target]
                for t in names:
                    yield node.lineno, t, node.level
            elif node.module and node.module.split(".")[0] == "mgwarp":
                yield node.lineno, node.module, 0
                for a in node.names:
                    yield node.lineno, f"{node.module}.{a.name}", 0
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "mgwarp":
                    yield node.lineno, a.name, 0


def test_imports_point_down_the_layers():
    bad = []
    for path, module, is_pkg in sources():
        own = layer_of(module)
        for line, target, _ in imports(path, module, is_pkg):
            if target == "mgwarp" or target.startswith("mgwarp.__"):
                continue
            if layer_of(target) > own:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {module} (layer {own}) imports {target} (layer {layer_of(target)})")
    assert not bad, "\n".join(bad)


# Packages of one layer that must not import each other (evaluation loads checkpoints and devices without training's code).
SIBLINGS = [("mgwarp.training", "mgwarp.evaluation")]


def test_siblings_do_not_import_each_other():
    bad = []
    for path, module, is_pkg in sources():
        for a, b in SIBLINGS + [(b, a) for a, b in SIBLINGS]:
            if module.startswith(a + "."):
                bad += [f"{path.relative_to(ROOT)}:{line}: {module} imports {t}" for line, t, _ in imports(path, module, is_pkg)
                        if t == b or t.startswith(b + ".")]
    assert not bad, "\n".join(bad)


# Modules of mgwarp.kernels no module outside it imports. (kernels._raster_constants is read outside: render.py's contract
# checks and the viewer's SH colour use its numbers; it imports neither Warp nor torch.)
INSIDES = ("._bridge", "._torch_ref", "._raster_device", "._raster_project", "._raster_blend")


def test_one_import_spelling_and_the_kernels_insides():
    bad = []
    for path, module, is_pkg in sources():
        for line, target, level in imports(path, module, is_pkg):
            where = f"{path.relative_to(ROOT)}:{line}"
            if level > 1:
                bad.append(f"{where}: a parent-relative import of {target} (spell it mgwarp.…)")
            if any(inside in target for inside in INSIDES) and not module.startswith("mgwarp.kernels"):
                bad.append(f"{where}: {target} is inside mgwarp.kernels (use the package's face)")
    assert not bad, "\n".join(bad)
