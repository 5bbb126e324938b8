import numpy as np
import pytest
import torch

from kipode._checks import (
    ShapeError,
    as_tensor,
    check_finite,
    check_shape,
    flatten_batch_dims,
    unflatten_batch_dims,
)
from kipode._env import quick_mode


def test_check_shape_accepts_and_rejects():
    check_shape(torch.zeros(3, 3), ("*", 3, 3), "R")
    check_shape(torch.zeros(5, 2, 3, 3), ("*", 3, 3), "R")
    check_shape(torch.zeros(7, 3), (None, 3), "points")
    with pytest.raises(ShapeError, match=r"R: expected shape \(\*, 3, 3\), got \(3,\)"):
        check_shape(torch.zeros(3), ("*", 3, 3), "R")
    with pytest.raises(ShapeError, match="points"):
        check_shape(torch.zeros(2, 7, 3), (None, 3), "points")


def test_check_finite_names_argument():
    check_finite(torch.zeros(3), "x")
    with pytest.raises(ValueError, match="x: must be finite, found 1 NaN and 1 infinite"):
        check_finite(torch.tensor([0.0, float("nan"), float("inf")]), "x")


def test_as_tensor_keeps_numpy_precision():
    assert as_tensor(np.zeros(2, np.float32), "x").dtype == torch.float32
    assert as_tensor(np.zeros(2, np.float64), "x").dtype == torch.float64
    assert as_tensor([1.0], "x").dtype == torch.get_default_dtype()
    with pytest.raises(TypeError, match="x"):
        as_tensor(object(), "x")


def test_batch_round_trip():
    x = torch.arange(2 * 4 * 9.0).reshape(2, 4, 3, 3)
    flat, batch = flatten_batch_dims(x, end_dim=-3)
    assert flat.shape == (8, 3, 3)
    torch.testing.assert_close(unflatten_batch_dims(flat, batch), x)
    flat, batch = flatten_batch_dims(torch.zeros(3, 3), end_dim=-3)
    assert flat.shape == (1, 3, 3) and unflatten_batch_dims(flat, batch).shape == (3, 3)


QUICK_CASES = [
    ({"KIPODE_QUICK": "1"}, True),
    ({"KIPODE_QUICK": "0", "CI": "true"}, False),
    ({"CI": "true"}, True),
    ({}, False),
]


@pytest.mark.parametrize(("env", "want"), QUICK_CASES)
def test_quick_mode(monkeypatch, env, want):
    monkeypatch.delenv("KIPODE_QUICK", raising=False)
    monkeypatch.delenv("CI", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    assert quick_mode() is want


def test_as_tensor_explicit_dtype_keeps_python_float_precision():
    import math

    x = as_tensor(math.pi / 2, "x", dtype=torch.float64)
    assert x.dtype == torch.float64 and float(x) == math.pi / 2


def test_cpu_has_native_bf16_reads_the_cpu_flags(tmp_path):
    from kipode._env import cpu_has_native_bf16

    avx2 = tmp_path / "avx2"
    avx2.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n\n"
                    "processor\t: 1\nflags\t\t: fpu avx2\n")
    zen4 = tmp_path / "zen4"
    zen4.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512f avx512_bf16 avx512_vnni\n")
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd bf16 i8mm\n")
    assert cpu_has_native_bf16(str(avx2)) is False
    assert cpu_has_native_bf16(str(zen4)) is True and cpu_has_native_bf16(str(arm)) is True
    assert cpu_has_native_bf16(str(tmp_path / "missing")) is None
