"""The import structure docs/architecture.md draws: every project import (top-level or inside a function) points down the
layers; one spelling (mgwarp.x, siblings by a single dot); the kernels' insides stay inside. Read from the sources (AST)."""

from __future__ import annotations

import ast
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
# source folder -> installed package (pyproject's package-dir)
PACKAGES = {
    "mgwarp": "mgwarp",
    "kernels": "mgwarp.kernels",
    "tasks": "mgwarp.tasks",
    "cli": "mgwarp.cli",
    "configs": "mgwarp.configs",
}

# Lowest first: a module may import its own layer and the layers below, never one above.
LAYERS = [
    [
        "mgwarp.io",
        "mgwarp.geometry",
        "mgwarp.rig",
        "mgwarp.device",
        "mgwarp.timing",
        "mgwarp.procs",
        "mgwarp.schema",
        "mgwarp.configs",
    ],
    ["mgwarp.config"],
    ["mgwarp.kernels", "mgwarp.viz", "mgwarp.synthetic"],
    ["mgwarp.data.episode", "mgwarp.data.store", "mgwarp.data.fixture"],
    ["mgwarp.tasks"],
    ["mgwarp.observation"],
    ["mgwarp.data.dataset", "mgwarp.data"],
    ["mgwarp.splatting", "mgwarp.checkpoint", "mgwarp.runs", "mgwarp.pretrained"],
    ["mgwarp.models"],
    ["mgwarp.training", "mgwarp.evaluation"],  # side by side: neither imports the other (SIBLINGS)
    ["mgwarp.stages"],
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
                bad += [
                    f"{path.relative_to(ROOT)}:{line}: {module} imports {t}"
                    for line, t, _ in imports(path, module, is_pkg)
                    if t == b or t.startswith(b + ".")
                ]
    assert not bad, "\n".join(bad)


# Modules of mgwarp.kernels no module outside it imports. (kernels._raster_constants is read outside: the splatting's contract
# checks (mgwarp/splatting.py) and the viewer's SH colour use its numbers; it imports neither Warp nor torch.)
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


def _import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports anywhere in its file (a function's body too). ``from P import x`` is an
    edge to ``P.x`` when that is a module, else to ``P``; a module's own enclosing packages are left out (importing a
    submodule runs them first: that is no circle of the code's making)."""
    src = list(sources())
    known = {m for _, m, _ in src}
    graph: dict[str, set[str]] = {}
    for path, module, is_pkg in src:
        edges = graph.setdefault(module, set())
        for _, target, _ in imports(path, module, is_pkg):
            t = target if target in known else target.rsplit(".", 1)[0]
            if t not in known or t == module or module.startswith(t + "."):
                continue
            edges.add(t)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    """No two project modules import each other, directly or round a longer loop, counting imports inside functions (a
    lazy import hides a circle from Python, not from the reader)."""
    graph = _import_graph()
    cycles = _cycles(graph)
    lines = []
    for comp in cycles:
        lines.append(
            " <-> ".join(comp) + ": " + "; ".join(f"{a} imports {b}" for a in comp for b in sorted(graph[a]) if b in comp)
        )
    assert not cycles, "\n".join(lines)


# The camera rig's facts have one owner, mgwarp/rig.py: no other library module spells a camera's name (a docstring may).
CAMERA_NAMES = {"front", "left_shoulder", "right_shoulder", "wrist"}
NOT_CAMERAS = {("mgwarp.tasks.sim.robot", "wrist")}  # the gripper's wrist box


def _docstrings(tree) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                out.add(id(first.value))
    return out


def test_camera_names_only_in_the_rig():
    bad = []
    for path, module, _ in sources():
        if module == "mgwarp.rig":
            continue
        tree = ast.parse(path.read_text())
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Constant)
                and node.value in CAMERA_NAMES
                and id(node) not in docs
                and (module, node.value) not in NOT_CAMERAS
            ):
                bad.append(f"{path.relative_to(ROOT)}:{node.lineno}: the camera name {node.value!r} (use mgwarp.rig's constants)")
    assert not bad, "\n".join(bad)


# (the eval/ folder's name is also the verb's, so it is not scanned: its owner is mgwarp.runs.EVAL all the same)
RUN_PATHS = {"config.yaml", "metrics.csv", "checkpoints", "trained.json", "last.safetensors", "best.safetensors"}
RUN_PATH_OWNERS = {"mgwarp.runs", "mgwarp.checkpoint"}


def test_run_directory_names_only_in_runs_and_checkpoint():
    """A run directory's file and folder names are spelled by mgwarp.runs (and the checkpoint files' by mgwarp.checkpoint)
    alone; everyone else calls their functions, so the layout has one owner."""
    bad = []
    for path, module, _ in sources():
        if module in RUN_PATH_OWNERS:
            continue
        tree = ast.parse(path.read_text())
        docs = _docstrings(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value in RUN_PATHS and id(node) not in docs:
                bad.append(
                    f"{path.relative_to(ROOT)}:{node.lineno}: the run path {node.value!r} (use mgwarp.runs / mgwarp.checkpoint)"
                )
    assert not bad, "\n".join(bad)


# Room sizes issue 28 set (a room that outgrows them holds more than one thing): the training loop, its run(), and every
# file of the kernels.
ROOM_LINES = {"mgwarp/training/trainer.py": 300, **{f"kernels/{p.name}": 400 for p in (ROOT / "kernels").glob("*.py")}}
FUNCTION_LINES = {("mgwarp/training/trainer.py", "Trainer.run"): 50}


def test_rooms_stay_small():
    bad = [
        f"{f}: {n} lines (at most {cap})"
        for f, cap in ROOM_LINES.items()
        if (n := len((ROOT / f).read_text().splitlines())) > cap
    ]
    for (f, name), cap in FUNCTION_LINES.items():
        cls, fn = name.split(".")
        tree = ast.parse((ROOT / f).read_text())
        node = next(
            m for c in tree.body if isinstance(c, ast.ClassDef) and c.name == cls for m in c.body if getattr(m, "name", "") == fn
        )
        if (n := node.end_lineno - node.lineno + 1) > cap:
            bad.append(f"{f}: {name} is {n} lines (at most {cap})")
    assert not bad, "\n".join(bad)
