"""Input validation and batch-shape helpers shared by the whole library.

Public functions validate their inputs with these helpers instead of ``assert``
(asserts vanish under ``python -O``). Every error names the argument, what was
expected and what was given, never the tensor's values.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = [
    "ShapeError",
    "as_tensor",
    "check_shape",
    "check_finite",
    "is_positive_int",
    "flatten_batch_dims",
    "unflatten_batch_dims",
]


class ShapeError(ValueError):
    """A tensor argument has the wrong number of dimensions or the wrong size."""


def as_tensor(x, name: str, *, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
    """Convert a tensor, numpy array or nested sequence to a torch tensor.

    Floating numpy arrays keep their precision (float32 stays float32, float64
    stays float64); integer and boolean inputs are returned as they are unless
    ``dtype`` asks for a conversion.

    Args:
        x: tensor-like input.
        name: the argument's name, used in error messages.
        dtype: optional dtype to convert to.
        device: optional device to move to.

    Returns:
        A ``torch.Tensor``.

    Example:
        >>> as_tensor([1.0, 2.0], "x").dtype
        torch.float32
    """
    if isinstance(x, torch.Tensor):
        t = x
    elif isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        try:
            t = torch.as_tensor(np.asarray(x))
        except (TypeError, ValueError) as err:
            raise TypeError(f"{name}: expected a tensor or array, got {type(x).__name__}") from err
        if t.dtype == torch.float64 and dtype is None:
            # Python floats become float64 in numpy; torch's default float is float32.
            # With an explicit dtype we convert once, below, without a lossy detour.
            t = t.to(torch.get_default_dtype())
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device)
    return t


def check_shape(x: torch.Tensor, spec: Sequence, name: str) -> None:
    """Check that ``x`` has the shape described by ``spec``.

    ``spec`` is a sequence of ints (an exact size), ``None`` (any size) and at
    most one leading ``"*"`` (any number of batch dimensions, including none).

    Raises:
        ShapeError: naming ``name``, the expected and the actual shape.

    Example:
        >>> check_shape(torch.zeros(2, 5, 3, 3), ("*", 3, 3), "R")
        >>> check_shape(torch.zeros(3, 4), ("*", 3, 3), "R")
        Traceback (most recent call last):
        ...
        kipode._checks.ShapeError: R: expected shape (*, 3, 3), got (3, 4)
    """
    spec = tuple(spec)
    batched = len(spec) > 0 and spec[0] == "*"
    core = spec[1:] if batched else spec
    shape = tuple(x.shape)
    pretty = "(" + ", ".join("*" if s == "*" else ("?" if s is None else str(s)) for s in spec) + ")"
    if len(spec) == 1 and batched:
        return
    ok = len(shape) >= len(core) if batched else len(shape) == len(core)
    if ok:
        tail = shape[len(shape) - len(core):]
        ok = all(want is None or want == got for want, got in zip(core, tail))
    if not ok:
        raise ShapeError(f"{name}: expected shape {pretty}, got {shape}")


def is_positive_int(x) -> bool:
    """True for an ``int`` or numpy integer ``>= 1`` (``True`` is a bool, not a count)."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 1


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise a ``ValueError`` naming ``name`` if ``x`` holds a NaN or an infinity."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        n_nan = int(torch.isnan(x).sum())
        n_inf = int(torch.isinf(x).sum())
        raise ValueError(f"{name}: must be finite, found {n_nan} NaN and {n_inf} infinite values")


def flatten_batch_dims(x: torch.Tensor, end_dim: int) -> tuple[torch.Tensor, torch.Size]:
    """Flatten the leading batch dimensions of ``x`` into one.

    Args:
        x: tensor of shape ``(*, d1, ..., dk)``.
        end_dim: index (negative) of the last batch dimension, e.g. ``-3`` for
            ``(*, 3, 3)`` rotation matrices.

    Returns:
        ``(x_flat, batch_shape)`` with ``x_flat`` of shape ``(B, d1, ..., dk)``.

    Example:
        >>> flat, batch = flatten_batch_dims(torch.zeros(2, 4, 3, 3), end_dim=-3)
        >>> tuple(flat.shape), tuple(batch)
        ((8, 3, 3), (2, 4))
    """
    core = x.shape[end_dim + 1:] if end_dim != -1 else torch.Size()
    batch_shape = x.shape[: x.dim() + end_dim + 1]
    return x.reshape(-1, *core), batch_shape


def unflatten_batch_dims(x: torch.Tensor, batch_shape: torch.Size) -> torch.Tensor:
    """Undo :func:`flatten_batch_dims`: ``(B, ...)`` back to ``(*batch_shape, ...)``.

    Also right for an empty batch shape and a 1-D ``x`` (a batch of scalars).

    Example:
        >>> unflatten_batch_dims(torch.zeros(1), torch.Size()).shape
        torch.Size([])
    """
    return x.reshape(tuple(batch_shape) + tuple(x.shape[1:]))
