"""Tests of the top-level package: lazy re-exports (PEP 562) and their contract."""

from __future__ import annotations

import subprocess
import sys

import pytest

import kipode


def test_import_kipode_loads_nothing_heavy():
    """``import kipode`` alone must not import torch, trimesh, healpy, roma or matplotlib (a render
    worker, the CLI's ``--help`` and a notebook's first cell all pay for what it loads)."""
    code = ("import sys, kipode; heavy = [m for m in ('torch', 'trimesh', 'healpy', 'roma', 'matplotlib', "
            "'kipode.so3', 'kipode.model', 'kipode.rendering') if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_every_exported_name_resolves_to_its_module():
    import kipode.rendering  # noqa: F401 - binding the renderer's module must not shadow the function

    modules = kipode._EXPORTS
    for name in kipode.__all__:
        value = getattr(kipode, name)
        if name != "__version__":
            assert value is getattr(sys.modules[modules[name]], name), name
    assert callable(kipode.render) and kipode.render.__module__ == "kipode.rendering"
    assert kipode.so3 is sys.modules["kipode.so3"]  # submodules too, without an explicit import
    assert set(kipode.__all__) - {"__version__"} == set(modules)
    assert {"healpix_grid", "so3", "train"} <= set(dir(kipode))


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="module 'kipode' has no attribute 'healpix_grd'"):
        kipode.healpix_grd  # noqa: B018 - the access is the test
    assert not hasattr(kipode, "not_a_module")


def test_from_kipode_import_render_is_the_function_in_a_fresh_process():
    code = ("from kipode import render; import kipode.rendering, kipode; "
            "print(callable(render), render is kipode.render, type(kipode.rendering).__name__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True", "module"]


def test_no_module_imports_another_modules_private_name():
    """One job per module: a name shared between modules is public where it lives (dunders aside)."""
    import ast
    from pathlib import Path

    root = Path(kipode.__file__).parent
    bad = []
    for path in root.rglob("*.py"):
        module = ".".join(("kipode", *path.relative_to(root).with_suffix("").parts)).removesuffix(".__init__")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("kipode"):
                private = [a.name for a in node.names
                           if a.name.startswith("_") and not a.name.startswith("__")]
                if private and node.module != module:
                    bad.append(f"{path.relative_to(root)}:{node.lineno} imports {private} from {node.module}")
    assert bad == []


def test_module_sizes_stay_small():
    from pathlib import Path

    root = Path(kipode.__file__).parent
    lines = {p.relative_to(root).as_posix(): len(p.read_text().splitlines()) for p in root.rglob("*.py")}
    assert lines["evaluate.py"] < 600 and lines["train.py"] < 600
    assert {name: n for name, n in lines.items() if n > 850} == {}
