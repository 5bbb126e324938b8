"""Ideal-network heatmaps: what a perfect keypoint network would output, for references and tests.

Where no trained model is at hand (quick mode, smoke runs) or where the question is what the
method could do with perfect heatmaps, these stand in for the network:

* :func:`oracle_log_heatmaps`: a Gaussian of ``sigma`` pixels at each true projected keypoint,
  exactly the training target (:func:`kipode.data.crops.gaussian_log_heatmaps`) in log form;
* :func:`symmetric_oracle_log_heatmaps`: a network honest about an object's symmetries, the equal
  mixture over the symmetries of the Gaussians at the moved keypoints (the paper's Fig. 1);
* :func:`symmetry_mixtures`: the symmetries the command line's symmetric oracle mixes over.

Every heatmap is a normalised log-softmax over the crop's pixels (``[..., i, v, u]``).
"""

from __future__ import annotations

import math

import torch

from kipode._checks import as_tensor, check_finite, check_shape
from kipode.camera import project, transform_points
from kipode.data.crops import gaussian_log_heatmaps

__all__ = ["oracle_log_heatmaps", "symmetric_oracle_log_heatmaps", "symmetry_mixtures",
           "ORACLE_TURNS"]

#: Turns about a continuous symmetry axis in the symmetric oracle's mixture: 2 degree steps keep
#: its ellipses smooth (neighbouring Gaussians < 1 px apart on a 64 px crop).
ORACLE_TURNS = 180


def oracle_log_heatmaps(keypoints_2d, size: int, sigma: float = 1.0) -> torch.Tensor:
    """Log-heatmaps of a perfect network: a Gaussian of width ``sigma`` at each true keypoint.

    ``log p(k_i = (u, v))`` is a log-softmax over the ``size x size`` pixels of
    ``-|(u, v) - k_i|^2 / (2 sigma^2)``, so every channel is normalised and finite everywhere
    (a keypoint outside the crop still gives a valid, off-centre heatmap). This is the
    training target (:func:`kipode.data.crops.gaussian_log_heatmaps`; sigma = 1 px in section 3.2),
    used where no trained model is at hand: the explorer's quick mode, smoke runs, and an "ideal
    network" reference.

    Args:
        keypoints_2d: projected keypoints in crop pixels ``(u, v)``, shape ``(*, N, 2)``.
        size: the crop side ``r`` in pixels.
        sigma: the Gaussian's standard deviation in pixels, positive.

    Returns:
        ``(*, N, r, r)`` log-heatmaps (``[..., i, v, u]``) in the dtype of ``keypoints_2d``
        (float32 for integer input).

    Example:
        >>> h = oracle_log_heatmaps(torch.tensor([[3.0, 5.0]]), size=8)
        >>> h.shape, tuple(int(i) for i in divmod(int(h[0].argmax()), 8))
        (torch.Size([1, 8, 8]), (5, 3))
        >>> round(float(h.exp().sum()), 4)
        1.0
    """
    kp = as_tensor(keypoints_2d, "keypoints_2d")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, ("*", None, 2), "keypoints_2d")
    check_finite(kp, "keypoints_2d")
    return gaussian_log_heatmaps(kp, size, sigma)  # (*, N, r, r): the training targets' Gaussian, in logs


def symmetric_oracle_log_heatmaps(keypoints, R, t, K, symmetries, size: int, sigma: float = 1.0,
                                  centre=None) -> torch.Tensor:
    """Log-heatmaps of a perfect network that cannot tell the symmetric poses apart.

    An object symmetry ``S`` makes the pose ``R S`` look exactly like ``R``, so a network honest
    to the image has, for keypoint ``i``, the equal mixture over the symmetries of Gaussians at
    the keypoint moved by each of them (the paper's Fig. 1: two peaks for the clamp, ellipses
    for a surface of revolution):

    ``p(k_i | I) = (1/|S|) sum_S N(k_i; proj(R (S (K_i - c) + c) + t), sigma^2)``,

    with ``c`` a point on the symmetry axes (``centre``). With the identity alone it equals
    :func:`oracle_log_heatmaps` at the true projections. Every channel is normalised (a mixture
    of normalised heatmaps).

    Args:
        keypoints: object-frame keypoints ``K_i``, metres, shape ``(N, 3)``.
        R: the true rotation ``cam_R_obj``, shape ``(3, 3)``.
        t: the true translation, metres, shape ``(3,)``.
        K: the crop's intrinsics, shape ``(3, 3)``.
        symmetries: the rotations ``S`` to mix over, identity included, shape ``(S, 3, 3)``
            (e.g. ``ObjectModel.symmetries()``; a continuous symmetry as its sampled turns).
        size: the crop side ``r`` in pixels.
        sigma: the Gaussians' width in pixels, positive.
        centre: a point ``c`` on the symmetry axes, object frame, metres, shape ``(3,)``
            (default: the origin, where kipode's procedural objects have their axes).

    Returns:
        ``(N, r, r)`` log-heatmaps (``[i, v, u]``) in the dtype of ``keypoints`` (float32 for
        integer input).

    Example:
        >>> K = torch.tensor([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]], dtype=torch.float64)
        >>> half_turn = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
        >>> S = torch.stack([torch.eye(3, dtype=torch.float64), half_turn])
        >>> kp = torch.tensor([[0.05, 0.0, 0.0]], dtype=torch.float64)
        >>> h = symmetric_oracle_log_heatmaps(kp, torch.eye(3), torch.tensor([0.0, 0, 1]), K, S, size=32)
        >>> [round(float(h[0, 16, u].exp()), 3) for u in (11, 16, 21)]  # two peaks, 5 px either side
        [0.08, 0.0, 0.08]
    """
    kp = as_tensor(keypoints, "keypoints")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    Rm = as_tensor(R, "R", dtype=kp.dtype)
    check_shape(Rm, (3, 3), "R")
    tv = as_tensor(t, "t", dtype=kp.dtype)
    check_shape(tv, (3,), "t")
    S = as_tensor(symmetries, "symmetries", dtype=kp.dtype)
    check_shape(S, (None, 3, 3), "symmetries")
    if S.shape[0] == 0:
        raise ValueError("symmetries: empty; pass at least the identity")
    c = kp.new_zeros(3) if centre is None else as_tensor(centre, "centre", dtype=kp.dtype)
    check_shape(c, (3,), "centre")
    moved = (kp - c) @ S.transpose(-1, -2) + c  # (S, N, 3): S (K_i - c) + c
    uv = project(transform_points(Rm, tv, moved), K)  # (S, N, 2) crop pixels
    log_h = oracle_log_heatmaps(uv, size, sigma)  # (S, N, r, r), each channel normalised
    return torch.logsumexp(log_h, dim=0) - math.log(S.shape[0])  # (N, r, r): the equal mixture


def symmetry_mixtures(objects, n_continuous: int = ORACLE_TURNS) -> dict[int, torch.Tensor]:
    """obj_id -> the symmetries ``(S, 3, 3)`` (identity first) of each symmetric object in ``objects``.

    What ``python -m kipode evaluate --oracle-symmetric`` mixes the oracle's Gaussians over; a
    continuous symmetry is sampled as ``n_continuous`` turns. Objects without a symmetry besides
    the identity are left out (they get one Gaussian per keypoint).

    Args:
        objects: ``ObjectModel`` objects (procedural, or a dataset's own).
        n_continuous: turns about a continuous symmetry axis.

    Example:
        >>> from kipode.objects import default_objects
        >>> {i: tuple(S.shape) for i, S in symmetry_mixtures(default_objects(), 8).items()}
        {2: (2, 3, 3), 4: (8, 3, 3)}
    """
    out = {o.obj_id: o.symmetries(n_continuous) for o in objects}
    return {i: S for i, S in out.items() if S.shape[0] > 1}
