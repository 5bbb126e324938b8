"""How the likelihood engine runs (private): look-up tables, the grid kernels, torch.compile, chunks.

:mod:`kipode.likelihood` holds the mathematics (Eq. 3, 4, 6, the out-of-crop floor, the
translation grid); this module holds the machinery that evaluates it fast, and nothing here
changes a result beyond float rounding:

* :func:`lookup_tables`, :func:`pixel_index`, :func:`read`: the flat tables of the log-heatmaps
  that one index reads all four bilinear corners from, and the gather + interpolation;
* :func:`grid_indices` (stage 1) and :func:`reduce_eager` / :func:`reduce_fused` (stage 2) of a
  chunk of rotations against the separable ``T x T`` translation grid; the second stage is written
  twice, the same maths for two runtimes: few large ops for eager PyTorch, plain pointwise ops
  that ``torch.compile`` (inductor, C++ on the CPU) fuses into one loop nest;
* :func:`compiled_chunk`, :func:`use_compile` and :func:`grid_logsumexp`: compile once per
  process and device type, the chunk-size policy, and the eager fallback when compiling fails.

The switch ``KIPODE_COMPILE`` (1 or 0) overrides the automatic choice of :func:`use_compile`.
"""

from __future__ import annotations

import os
import warnings

import torch

__all__ = ["lookup_tables", "pixel_index", "read", "grid_indices", "reduce_eager", "reduce_fused",
           "compiled_chunk", "use_compile", "grid_logsumexp", "AUTO_COMPILE_POSES"]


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


def reduce_eager(rows, cols, wu, wv, t00, t01, t10, t11, inv_tau):
    """Stage 2, for the eager runtime (few big ops: ``index_select``, ``lerp``): ``(m,)``.

    Gathers ``(m, T_y, T_x, N)`` keypoints last, sums the keypoints (Eq. 6 / Eq. 4 / tau) and
    log-sum-exps the ``T_y * T_x`` translations.
    """
    idx = rows[:, :, None, :] + cols[:, None, :, :]  # (m, T_y, T_x, N)
    if wu is None:
        val = read((t00,), idx, None, None)
    else:
        val = read((t00, t01, t10, t11), idx, wu[:, None, :, :], wv[:, :, None, :])
    L = val.sum(-1) * inv_tau  # (m, T_y, T_x)
    return torch.logsumexp(L.flatten(1), -1)


def reduce_fused(rows, cols, wu, wv, t00, t01, t10, t11, inv_tau):
    """Stage 2, written for inductor (the same maths as :func:`reduce_eager`): ``(m,)``.

    Plain indexing and ``a + w * (b - a)`` lower to one loop nest over ``(m, T_y, T_x)`` with the
    keypoints as a vector lane; the four tables are strided views of one ``(P, 4)`` array, so a
    pixel's corners share a cache line.
    """
    idx = rows[:, :, None, :] + cols[:, None, :, :]  # (m, T_y, T_x, N)
    if wu is None:
        val = t00[idx]
    else:
        wu, wv = wu[:, None, :, :], wv[:, :, None, :]
        a, b, c, d = t00[idx], t01[idx], t10[idx], t11[idx]
        top = a + wu * (b - a)
        bottom = c + wu * (d - c)
        val = top + wv * (bottom - top)
    L = val.sum(-1) * inv_tau  # (m, T_y, T_x)
    return torch.logsumexp(L.flatten(1), -1)


def _eager_chunk(Rc, geo, tables, inv_tau, r, bilinear):
    return reduce_eager(*grid_indices(Rc, *geo, r, bilinear), *tables, inv_tau)


_COMPILED: dict = {}
_COMPILE_FAILED: set = set()
_COMPILED_SHAPES: set = set()
# torch.compile specialises on shapes and dtypes; dynamo recompiles a function at most 8 times and
# then runs it eagerly (the fused stage is slow eagerly), so beyond this many configurations the
# eager kernels are used instead.
_MAX_COMPILED_SHAPES = 6


def compiled_chunk(device_type: str, shape_key=None):
    """The two stages under ``torch.compile``, built once per device type.

    ``None`` after a compiler failure, or when ``shape_key`` (the static shapes and dtype of a call)
    would be one configuration too many.
    """
    if device_type in _COMPILE_FAILED:
        return None
    if shape_key is not None and shape_key not in _COMPILED_SHAPES:
        if len(_COMPILED_SHAPES) >= _MAX_COMPILED_SHAPES:
            return None
        _COMPILED_SHAPES.add(shape_key)
    if device_type not in _COMPILED:
        # indices are in range by construction (clamped; the floor row and column): no index asserts
        opts = {"assert_indirect_indexing": False}
        stage1 = torch.compile(grid_indices, dynamic=False, fullgraph=True, options=opts)
        stage2 = torch.compile(reduce_fused, dynamic=False, fullgraph=True, options=opts)

        def chunk(Rc, geo, tables, inv_tau, r, bilinear):
            return stage2(*stage1(Rc, *geo, r, bilinear), *tables, inv_tau)

        _COMPILED[device_type] = chunk
    return _COMPILED[device_type]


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



def grid_logsumexp(Rf: torch.Tensor, geo: tuple, tables: tuple, inv_tau: torch.Tensor, r: int,
                   bilinear: bool, *, chunk_size: int | None, compile: bool | None) -> torch.Tensor:
    """``log sum_t exp(inv_tau * sum_i log p_i)`` over the translation grid, for rotations ``Rf (B, 3, 3)``.

    Runs the two stages chunk by chunk (bounded memory), compiled when :func:`use_compile` says
    so and eagerly otherwise; a compiler failure warns once and reruns the call eagerly.

    Args:
        Rf: ``(B, 3, 3)`` rotations, in the tables' dtype and device.
        geo: ``(keypoints (N, 3), t_est (3,), offsets (T,), fx, fy, cx, cy)``, the last four 0-d
            tensors (new values never recompile).
        tables: the four tables of :func:`lookup_tables`.
        inv_tau: 0-d tensor, ``1 / tau``.
        r: the crop side, pixels.
        bilinear: bilinear (True) or nearest (False) look-ups.
        chunk_size: rotations per chunk (``None``: about 8 M look-ups a chunk compiled, 0.5 M eager).
        compile: ``True``, ``False`` or ``None`` (see :func:`use_compile`).

    Returns:
        ``(B,)`` log-likelihoods in the tables' dtype.
    """
    n, T = geo[0].shape[0], geo[2].shape[0]
    B, dtype, device = Rf.shape[0], tables[0].dtype, tables[0].device
    chunk = None
    if use_compile(compile, B * T * T):
        # ~8 M look-ups a chunk: each chunk wakes the thread pool, which costs milliseconds under
        # OMP_WAIT_POLICY=PASSIVE (4x smaller chunks were ~30 % slower). A power of two: HEALPix grids
        # (72 * 8**s rotations) then split into whole chunks (4096 rotations at N=16, T=11).
        m = int(chunk_size) if chunk_size is not None else \
            1 << max(0, ((1 << 23) // (n * T * T)).bit_length() - 1)
        chunk = compiled_chunk(device.type, (device.type, dtype, n, r, T, m, bilinear))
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
                out[b0:b0 + k] = _eager_chunk(Rc, geo, tables, inv_tau, r, bilinear)
                continue
            if k < m:  # pad the last chunk: the compiled kernels keep one static shape
                Rc = torch.cat([Rc, Rc[:1].expand(m - k, 3, 3)])
            try:
                out[b0:b0 + k] = chunk(Rc, geo, tables, inv_tau, r, bilinear)[:k]
            except Exception as err:  # noqa: BLE001 - any compiler failure: the eager kernels, same maths
                _COMPILE_FAILED.add(device.type)
                _COMPILED.pop(device.type, None)
                warnings.warn(f"torch.compile of the likelihood kernel failed ({type(err).__name__}: {err}); "
                              "using the eager kernel", RuntimeWarning, stacklevel=3)
                return grid_logsumexp(Rf, geo, tables, inv_tau, r, bilinear, chunk_size=chunk_size,
                                      compile=False)
    return out
