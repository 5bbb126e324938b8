"""How the likelihood engine runs (private): look-up tables, the grid kernels, torch.compile, chunks.

:mod:`kipode.likelihood` holds the mathematics (Eq. 3, 4, 6, the out-of-crop floor, the
translation grid); this module holds the machinery that evaluates it fast, and nothing here
changes a result beyond float rounding:

* :func:`lookup_tables`, :func:`pixel_index`, :func:`read`: the flat tables of the log-heatmaps
  that one index reads all four bilinear corners from, and the gather + interpolation;
* :func:`grid_indices` (stage 1) and :func:`reduce_eager` / :func:`reduce_fused` (stage 2) of a
  chunk of rotations against the separable ``T x T`` translation grid; the second stage is written
  twice, the same maths for two runtimes: few large ops for eager PyTorch (:func:`gather_eager`),
  plain pointwise ops that ``torch.compile`` (inductor, C++ on the CPU) fuses into one loop nest
  (:func:`gather_fused`);
* a callable approximation replaces ``sum * (1/tau)``: it gets the gathered table
  ``(m, T_y, T_x, N)`` (:func:`combine_eager`, or :func:`compiled_combine`, which compiles the
  gathers together with the callable, once per callable), and the log-sum-exp over the
  translations runs eagerly on its ``(m, T_y, T_x)`` result, after the caller's check;
* :func:`compiled_chunk`, :func:`use_compile` and :func:`grid_logsumexp`: compile once per
  process and device type, the chunk-size policy, and the eager fallback when compiling fails.

The switch ``KIPODE_COMPILE`` (1 or 0) overrides the automatic choice of :func:`use_compile`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable

import torch

__all__ = ["lookup_tables", "pixel_index", "read", "grid_indices", "gather_eager", "gather_fused", "weigh",
           "reduce_eager", "reduce_fused", "combine_eager", "compiled_chunk", "compiled_combine",
           "use_compile", "grid_logsumexp", "AUTO_COMPILE_POSES"]


def lookup_tables(h: torch.Tensor, floor: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:
    """Four flat look-up tables ``(N * (r + 1)**2,)`` of log-heatmaps ``h`` ``(N, r, r)``.

    Entry ``(n, y, x)`` of table ``ab`` holds pixel ``(y + a, x + b)`` of channel ``n`` (the edge
    pixel repeated past the edge), so one index reads all four bilinear corners. Row ``r`` and
    column ``r`` hold the channel's ``floor`` ``(N,)`` (the out-of-crop value, see
    :func:`kipode.likelihood.out_of_crop_floor`): an index pointing there reads it from all four.
    """
    n, r, _ = h.shape
    floor = floor.to(dtype)
    hc = torch.maximum(h.to(dtype), floor[:, None, None])  # -inf pixels read as the floor
    e = torch.nn.functional.pad(hc[None], (0, 1, 0, 1), mode="replicate")[0]  # (N, r+1, r+1)
    tables = []
    for a in (0, 1):
        for b in (0, 1):
            t = floor[:, None, None].expand(n, r + 1, r + 1).clone()
            t[:, :r, :r] = e[:, a:a + r, b:b + r]
            tables.append(t.reshape(-1))
    return tuple(tables)


def pixel_index(u: torch.Tensor, v: torch.Tensor, r: int, bilinear: bool):
    """Column ``iu``, row ``iv`` (``r`` when outside the crop) and bilinear weights, elementwise."""
    in_u = (u >= -0.5) & (u <= r - 0.5)
    in_v = (v >= -0.5) & (v <= r - 0.5)
    uc = u.clamp(0, r - 1)
    vc = v.clamp(0, r - 1)
    if bilinear:
        fu, fv = torch.floor(uc), torch.floor(vc)
        wu, wv = uc - fu, vc - fv
    else:  # the pixel holding (u, v); a tie at .5 goes up
        fu, fv = torch.floor(uc + 0.5).clamp(max=r - 1), torch.floor(vc + 0.5).clamp(max=r - 1)
        wu = wv = None
    iu = torch.where(in_u, fu, r).to(torch.int32)
    iv = torch.where(in_v, fv, r).to(torch.int32)
    return iu, iv, wu, wv


def read(tables, idx, wu, wv):
    """Gather at flat ``idx`` and interpolate (``wu is None``: nearest, corner 00 only)."""
    flat = idx.reshape(-1)

    def at(t):  # index_select on a flat index: the fastest eager gather (no int64 copy)
        return t.index_select(0, flat).view(idx.shape)

    if wu is None:
        return at(tables[0])
    t00, t01, t10, t11 = tables
    top = torch.lerp(at(t00), at(t01), wu)
    bottom = torch.lerp(at(t10), at(t11), wu)
    return torch.lerp(top, bottom, wv)


def grid_indices(R, kp, t0, off, fx, fy, cx, cy, r: int, bilinear: bool):
    """Stage 1 of a chunk ``R (m, 3, 3)``: row and column indices and weights, each ``(m, T, N)``.

    ``u`` depends on the x offset only and ``v`` on the y offset only, so this is ``T + T`` values
    per rotation and keypoint, not ``T * T``. ``rows`` already holds the channel's offset into the
    flat tables (``n * (r + 1)**2 + iv * (r + 1)``); ``cols`` is ``iu``.
    """
    X = torch.einsum("mij,nj->mni", R, kp) + t0  # (m, N, 3)
    iz = 1.0 / X[..., 2]  # depth is checked positive before the kernel runs
    u = (fx * X[..., 0] * iz + cx)[:, None, :] + (fx * iz)[:, None, :] * off[:, None]  # (m, T_x, N)
    v = (fy * X[..., 1] * iz + cy)[:, None, :] + (fy * iz)[:, None, :] * off[:, None]  # (m, T_y, N)
    iu, iv, wu, wv = pixel_index(u, v, r, bilinear)
    base = torch.arange(kp.shape[0], device=R.device, dtype=torch.int32) * (r + 1) ** 2  # (N,)
    return base + iv * (r + 1), iu, wu, wv


def gather_eager(rows, cols, wu, wv, t00, t01, t10, t11):
    """The per-keypoint table ``(m, T_y, T_x, N)`` of a chunk, for the eager runtime (``index_select``)."""
    idx = rows[:, :, None, :] + cols[:, None, :, :]  # (m, T_y, T_x, N)
    if wu is None:
        return read((t00,), idx, None, None)
    return read((t00, t01, t10, t11), idx, wu[:, None, :, :], wv[:, :, None, :])


def gather_fused(rows, cols, wu, wv, t00, t01, t10, t11):
    """The per-keypoint table ``(m, T_y, T_x, N)`` of a chunk, written for inductor.

    Plain indexing and ``a + w * (b - a)`` lower to one loop nest over ``(m, T_y, T_x)`` with the
    keypoints as a vector lane; the four tables are strided views of one ``(P, 4)`` array, so a
    pixel's corners share a cache line.
    """
    idx = rows[:, :, None, :] + cols[:, None, :, :]  # (m, T_y, T_x, N)
    if wu is None:
        return t00[idx]
    wu, wv = wu[:, None, :, :], wv[:, :, None, :]
    a, b, c, d = t00[idx], t01[idx], t10[idx], t11[idx]
    top = a + wu * (b - a)
    bottom = c + wu * (d - c)
    return top + wv * (bottom - top)


def weigh(table, w):
    """``sum_i w_i table_i``: ``w`` 0-d (``1 / tau``, one multiply after the sum) or ``(N,)`` weights."""
    if w.dim() == 0:
        return table.sum(-1) * w
    return (table * w).sum(-1)


def reduce_eager(rows, cols, wu, wv, t00, t01, t10, t11, inv_tau):
    """Stage 2, for the eager runtime (few big ops: ``index_select``, ``lerp``): ``(m,)``.

    Gathers ``(m, T_y, T_x, N)`` keypoints last, weighs the keypoints (Eq. 6 / Eq. 4 / tau: a 0-d
    ``1 / tau``; per-keypoint weights ``(N,)``) and log-sum-exps the ``T_y * T_x`` translations.
    """
    L = weigh(gather_eager(rows, cols, wu, wv, t00, t01, t10, t11), inv_tau)  # (m, T_y, T_x)
    return torch.logsumexp(L.flatten(1), -1)


def reduce_fused(rows, cols, wu, wv, t00, t01, t10, t11, inv_tau):
    """Stage 2, written for inductor (the same maths as :func:`reduce_eager`): ``(m,)``."""
    L = weigh(gather_fused(rows, cols, wu, wv, t00, t01, t10, t11), inv_tau)  # (m, T_y, T_x)
    return torch.logsumexp(L.flatten(1), -1)


def combine_eager(rows, cols, wu, wv, t00, t01, t10, t11, combine):
    """Stage 2 of a callable approximation, eagerly: ``combine`` of the table, ``(m, T_y, T_x)``."""
    return combine(gather_eager(rows, cols, wu, wv, t00, t01, t10, t11))


_COMPILED: dict = {}
_COMPILE_FAILED: set = set()
_COMPILED_SHAPES: set = set()
# torch.compile specialises on shapes and dtypes; dynamo recompiles a function at most 8 times and
# then runs it eagerly (the fused stage is slow eagerly), so beyond this many configurations the
# eager kernels are used instead.
_MAX_COMPILED_SHAPES = 6


# indices are in range by construction (clamped; the floor row and column): no index asserts
_COMPILE_OPTIONS = {"assert_indirect_indexing": False}
_STAGE1: dict = {}
# Callable approximations compiled with the gathers: (callable, shape key) -> chunk. Dynamo keeps
# one cache per code object (the stage below) and gives up after a few entries, so only this many
# (callable, configuration) pairs are compiled per process; the rest run eagerly. The keys hold the
# callables, so an id is never reused while its entry lives.
_COMBINED: dict = {}
_COMBINE_FAILED: dict = {}  # key -> the callable (kept alive, so that its id is not reused)
_MAX_COMPILED_COMBINES = 6


def _compiled_stage1(device_type: str):
    if device_type not in _STAGE1:
        _STAGE1[device_type] = torch.compile(grid_indices, dynamic=False, fullgraph=True,
                                             options=_COMPILE_OPTIONS)
    return _STAGE1[device_type]


def _shape_slot(shape_key) -> bool:
    """Whether a configuration may be compiled (counted once: stage 1 is shared by every stage 2)."""
    if shape_key is not None and shape_key not in _COMPILED_SHAPES:
        if len(_COMPILED_SHAPES) >= _MAX_COMPILED_SHAPES:
            return False
        _COMPILED_SHAPES.add(shape_key)
    return True


def compiled_chunk(device_type: str, shape_key=None):
    """The two stages under ``torch.compile``, built once per device type.

    ``None`` after a compiler failure, or when ``shape_key`` (the static shapes and dtype of a call)
    would be one configuration too many.
    """
    if device_type in _COMPILE_FAILED or not _shape_slot(shape_key):
        return None
    if device_type not in _COMPILED:
        stage1 = _compiled_stage1(device_type)
        stage2 = torch.compile(reduce_fused, dynamic=False, fullgraph=True, options=_COMPILE_OPTIONS)

        def chunk(Rc, geo, tables, inv_tau, r, bilinear):
            return stage2(*stage1(Rc, *geo, r, bilinear), *tables, inv_tau)

        _COMPILED[device_type] = chunk
    return _COMPILED[device_type]


def _callable_key(combine):
    try:
        hash(combine)
        return combine  # equal callables (e.g. two robust(0.1, r=64)) share one compiled stage
    except TypeError:
        return ("id", id(combine))  # unhashable: by identity (the entry's value keeps it alive)


def compiled_combine(device_type: str, combine: Callable, shape_key=None):
    """The gathers and a callable approximation under ``torch.compile``: ``(m, T_y, T_x)`` per chunk.

    Built once per (callable, configuration). ``None`` after a compiler failure on this device,
    after this callable failed to compile, or beyond the budget of compiled configurations.
    """
    if device_type in _COMPILE_FAILED:
        return None
    ckey = _callable_key(combine)
    if ckey in _COMBINE_FAILED:
        return None
    key = (ckey, shape_key)
    if key not in _COMBINED:
        if len(_COMBINED) >= _MAX_COMPILED_COMBINES or not _shape_slot(shape_key):
            return None
        stage1 = _compiled_stage1(device_type)

        def stage2(rows, cols, wu, wv, t00, t01, t10, t11):
            return combine(gather_fused(rows, cols, wu, wv, t00, t01, t10, t11))

        stage2 = torch.compile(stage2, dynamic=False, fullgraph=True, options=_COMPILE_OPTIONS)

        def chunk(Rc, geo, tables, r, bilinear):
            return stage2(*stage1(Rc, *geo, r, bilinear), *tables)

        _COMBINED[key] = chunk
    return _COMBINED[key]


def use_compile(compile, n_poses: int) -> bool:
    """Resolve ``compile=None``: ``KIPODE_COMPILE`` (1 or 0) if set, else compile calls of at least
    :data:`AUTO_COMPILE_POSES` poses (below that, compiling costs more than it saves)."""
    if compile is not None:
        return bool(compile)
    flag = os.environ.get("KIPODE_COMPILE", "").strip().lower()
    if flag in ("1", "true", "yes"):
        return True
    if flag in ("0", "false", "no"):
        return False
    return n_poses >= AUTO_COMPILE_POSES


#: ``compile=None`` compiles a call of at least this many poses (recursion 3 x 11 x 11 is 4.46 M).
AUTO_COMPILE_POSES = 1 << 22



def grid_logsumexp(Rf: torch.Tensor, geo: tuple, tables: tuple, combine, r: int, bilinear: bool, *,
                   chunk_size: int | None, compile: bool | None,
                   check: Callable | None = None) -> torch.Tensor:
    """``log sum_t exp(L(R, t))`` over the translation grid, for rotations ``Rf (B, 3, 3)``.

    ``L`` is ``inv_tau * sum_i log p_i`` (the built-ins) or a callable's value of the per-keypoint
    table. Runs the two stages chunk by chunk (bounded memory), compiled when :func:`use_compile`
    says so and eagerly otherwise; a compiler failure warns once and reruns the call eagerly.

    Args:
        Rf: ``(B, 3, 3)`` rotations, in the tables' dtype and device.
        geo: ``(keypoints (N, 3), t_est (3,), offsets (T,), fx, fy, cx, cy)``, the last four 0-d
            tensors (new values never recompile).
        tables: the four tables of :func:`lookup_tables`.
        combine: weights for the fused built-in kernels, a 0-d ``1 / tau`` or ``(N,)`` per
            keypoint; or a callable mapping the table ``(m, T_y, T_x, N)`` to ``(m, T_y, T_x)``
            (compiled unless its ``compile`` attribute is ``False``).
        r: the crop side, pixels.
        bilinear: bilinear (True) or nearest (False) look-ups.
        chunk_size: rotations per chunk (``None``: about 8 M look-ups a chunk compiled, 0.5 M eager).
        compile: ``True``, ``False`` or ``None`` (see :func:`use_compile`).
        check: with a callable ``combine``, called as ``check(value, table_shape)`` on each chunk's
            value before the reduction (it raises on a bad value).

    Returns:
        ``(B,)`` log-likelihoods in the tables' dtype.
    """
    n, T = geo[0].shape[0], geo[2].shape[0]
    B, dtype, device = Rf.shape[0], tables[0].dtype, tables[0].device
    by_callable = callable(combine)
    chunk = None
    if use_compile(compile, B * T * T):
        # ~8 M look-ups a chunk: each chunk wakes the thread pool, which costs milliseconds under
        # OMP_WAIT_POLICY=PASSIVE (4x smaller chunks were ~30 % slower). A power of two: HEALPix grids
        # (72 * 8**s rotations) then split into whole chunks (4096 rotations at N=16, T=11).
        m = int(chunk_size) if chunk_size is not None else \
            1 << max(0, ((1 << 23) // (n * T * T)).bit_length() - 1)
        key = (device.type, dtype, n, r, T, m, bilinear)
        if not by_callable and combine.dim():  # per-keypoint weights: another specialisation
            key += ("weights",)
        if not by_callable:
            chunk = compiled_chunk(device.type, key)
        elif getattr(combine, "compile", True):  # a rule bound to one crop says False: eager
            chunk = compiled_combine(device.type, combine, key)
    if chunk is None:
        m = int(chunk_size) if chunk_size is not None else max(1, (1 << 19) // (n * T * T))  # cache-friendly
        m = min(m, B)
    else:
        t4 = torch.stack(tables, -1)  # (P, 4): the compiled gather reads a pixel's corners from one line
        tables = tuple(t4[:, c] for c in range(4))
    out = torch.empty(B, dtype=dtype, device=device)
    with torch.no_grad():
        for b0 in range(0, B, m):
            Rc = Rf[b0:b0 + m]
            k = Rc.shape[0]
            if chunk is None:
                idx = grid_indices(Rc, *geo, r, bilinear)
                if not by_callable:
                    out[b0:b0 + k] = reduce_eager(*idx, *tables, combine)
                    continue
                L = combine_eager(*idx, *tables, combine)
            else:
                if k < m:  # pad the last chunk: the compiled kernels keep one static shape
                    Rc = torch.cat([Rc, Rc[:1].expand(m - k, 3, 3)])
                try:
                    if not by_callable:
                        out[b0:b0 + k] = chunk(Rc, geo, tables, combine, r, bilinear)[:k]
                        continue
                    L = chunk(Rc, geo, tables, r, bilinear)
                except Exception as err:  # noqa: BLE001 - any compiler failure: the eager kernels, same maths
                    return _after_compile_failure(err, Rf, geo, tables, combine, r, bilinear,
                                                  chunk_size=chunk_size, check=check)
            if check is not None:
                check(L, (Rc.shape[0], T, T, n))
            out[b0:b0 + k] = torch.logsumexp(L[:k].flatten(1), -1)
    return out


def _after_compile_failure(err, Rf, geo, tables, combine, r, bilinear, *, chunk_size, check):
    device = tables[0].device
    if callable(combine):  # this callable cannot be traced: it runs eagerly from now on
        _COMBINE_FAILED[_callable_key(combine)] = combine
        name = getattr(combine, "name", None) or getattr(combine, "__name__", type(combine).__name__)
        what = f"the approximation {name!r} with the likelihood kernel"
    else:
        _COMPILE_FAILED.add(device.type)
        _COMPILED.pop(device.type, None)
        what = "the likelihood kernel"
    warnings.warn(f"torch.compile of {what} failed ({type(err).__name__}: {err}); using the eager kernel",
                  RuntimeWarning, stacklevel=4)
    return grid_logsumexp(Rf, geo, tables, combine, r, bilinear, chunk_size=chunk_size, compile=False,
                          check=check)
