"""Tests of the top-level package: lazy re-exports (PEP 562) and their contract."""

from __future__ import annotations

import subprocess
import sys

import pytest

import kipode


def test_import_kipode_loads_nothing_heavy():
    """``import kipode`` alone must not import torch, healpy or roma (a render worker, the CLI's
    ``--help`` and a notebook's first cell all pay for what it loads)."""
    code = ("import sys, kipode; heavy = [m for m in ('torch', 'healpy', 'roma', 'matplotlib') "
            "if m in sys.modules]; print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_every_exported_name_resolves_to_its_module():
    for name in kipode.__all__:
        value = getattr(kipode, name)
        if name != "__version__":
            assert value is getattr(sys.modules[kipode._EXPORTS[name]], name), name
    assert kipode.so3 is sys.modules["kipode.so3"]  # submodules too, without an explicit import
    assert set(kipode.__all__) - {"__version__"} == set(kipode._EXPORTS)
    assert {"healpix_grid", "so3", "train"} <= set(dir(kipode))


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="module 'kipode' has no attribute 'healpix_grd'"):
        kipode.healpix_grd  # noqa: B018 - the access is the test
    assert not hasattr(kipode, "not_a_module")
