"""The layer order of kipode's modules, and a test that every kipode import follows it.

``LAYERS`` is the one list of the layers, lowest first (README's "Layers" says the same). A module
may import modules of its own layer or below, never above; together the imports must form no loop.
Every ``import kipode...`` / ``from kipode... import`` counts, at module level and inside functions
alike (doctest lines are text, not imports). Function-local kipode imports are allowed only where a
heavy optional dependency needs one (healpy for a render worker, matplotlib, ipywidgets), at most
``MAX_LOCAL_IMPORTS`` in all.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "kipode"

#: kipode's layers, lowest first. A module's package prefix matches its submodules (``kipode.data``).
LAYERS: list[tuple[str, ...]] = [
    ("kipode._checks", "kipode._env", "kipode._io", "kipode._rng", "kipode._kernels", "kipode._configs"),
    ("kipode.so3", "kipode.camera", "kipode.data.bop_io", "kipode.paper", "kipode.seeds", "kipode.intervals",
     "kipode.viewpoints"),
    ("kipode.approximations",),
    ("kipode.likelihood",),
    ("kipode.distribution", "kipode.objects", "kipode.keypoints", "kipode.rendering", "kipode.toy",
     "kipode.history", "kipode.distributed"),
    ("kipode.metrics",),
    # the training records' figures (matplotlib, imported inside the functions that draw): the loss
    # curves that checkpoints export and training writes
    ("kipode.viz_history",),
    ("kipode.data.augment", "kipode.data.crops", "kipode.data.photos", "kipode.data.scenes",
     "kipode.data.synthetic", "kipode.data.render_config", "kipode.data.bop", "kipode.data.testset",
     "kipode.data.loading", "kipode.data.multiview_data",
     "kipode.config", "kipode.data.training_set", "kipode.data", "kipode.model"),
    ("kipode.baselines",),
    # the compute ledger: a budget on the reference clock (read by checkpoint's export)
    ("kipode.ledger",),
    ("kipode.checkpoint",),
    ("kipode.oracle",),
    # several views fused (the grids, normalisation and approximations of one view; data.crops' Gaussians)
    ("kipode.multiview",),
    ("kipode.cases",),
    ("kipode.evaluate",),
    ("kipode.methods",),
    ("kipode.calibration",),
    # the same instances scored with 1 .. K views fused (multiview's fusion over evaluate's protocol; the
    # fused tau fitted by calibration's rule)
    ("kipode.multiview_eval",),
    # lesson 11's experiments on fused views (pairs of views, the next best view trial)
    ("kipode.multiview_lab",),
    ("kipode.compare",),
    # one path from an evaluation's options to its numbers (the CLI, scripts and notebooks call it)
    ("kipode.pipeline",),
    ("kipode.train",),
    # training steps of several methods timed side by side: one clock for runs of other machines
    ("kipode.clock",),
    ("kipode.viz", "kipode.widgets"),
    ("kipode.recipes",),
    ("kipode.cli",),
    ("kipode", "kipode.__main__"),
]

MAX_LOCAL_IMPORTS = 10


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer_of(module: str) -> int:
    """The index in ``LAYERS`` of the longest listed name that is ``module`` or a package above it."""
    best, index = -1, None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best:
                best, index = len(name), i
    if index is None:
        raise AssertionError(f"{module}: in no layer of tests/test_layers.py's LAYERS; add it there")
    return index


def kipode_imports(path: Path) -> list[tuple[str, bool, int]]:
    """``(imported module, is function-local, line)`` for every kipode import of a file."""
    tree = ast.parse(path.read_text())
    top = {id(node) for node in tree.body}
    here = module_name(path)
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert not node.level, f"{here}:{node.lineno}: a relative import; kipode imports absolutely"
            target = node.module or ""
            if target == "kipode":  # `from kipode import distributed`: the submodules named
                targets = [f"kipode.{a.name}" if (ROOT / a.name).exists() or (ROOT / f"{a.name}.py").exists()
                           else "kipode" for a in node.names]
            else:
                targets = [target]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            if t == "kipode" or t.startswith("kipode."):
                out.append((t, id(node) not in top, node.lineno))
    return out


def all_imports() -> dict[str, list[tuple[str, bool, int]]]:
    return {module_name(p): kipode_imports(p) for p in sorted(ROOT.rglob("*.py"))}


def test_every_module_has_a_layer():
    for module in all_imports():
        layer_of(module)


def test_no_import_runs_up_the_layers():
    bad = []
    for module, imports in all_imports().items():
        for target, local, line in imports:
            if target == "kipode" and module != "kipode":  # `from kipode import __version__`
                continue
            if layer_of(target) > layer_of(module):
                bad.append(f"{module}:{line} imports {target}{' (function-local)' if local else ''}")
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_the_imports_close_no_loop():
    graph: dict[str, set[str]] = {}
    modules = set(all_imports())
    for module, imports in all_imports().items():
        graph[module] = {t for t, _, _ in imports if t in modules and t != module and t != "kipode"}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph.get(m, ())):
            if state.get(n) == 1:
                loop = stack[stack.index(n):] + [n]
                pytest.fail("import loop: " + " -> ".join(loop))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)


def test_few_function_local_imports():
    local = [f"{module}:{line} {target}" for module, imports in all_imports().items()
             for target, is_local, line in imports if is_local]
    assert len(local) <= MAX_LOCAL_IMPORTS, f"{len(local)} function-local imports:\n" + "\n".join(local)
