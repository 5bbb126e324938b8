"""Several calibrated views of one static object fused into one distribution; the next best view.

The scheme. Views of a static object are independent given its pose, so the posterior over the
object's *world* pose is the product of the views' likelihoods, each read at the pose as its own
camera sees it:

    ``log p(world_T_obj | views) = sum_k log L_k(cam_k_T_world @ world_T_obj) + const``,

with ``cam_R_obj = cam_R_world @ world_R_obj`` and ``cam_t_obj = cam_R_world @ world_t_obj +
cam_t_world`` (a :class:`View` holds its camera's pose ``x_cam = cam_R_world @ x_world +
cam_t_world``, metres). ``L_k`` is the single-view pose log-likelihood of
:func:`kipode.likelihood.pose_log_likelihood` with the view's own approximation (Eq. 6 by default,
any :mod:`kipode.approximations` object per view); nothing of the heatmap look-up is redone here.

The pose grid. Rotations are the HEALPix grid over ``world_R_obj`` (:func:`kipode.so3.healpix_grid`).
Translations are the *first* view's image-plane grid expressed in the world frame
(:func:`world_translation_grid`): the single-view protocol's ``T x T`` points ``t_est + (dx, dy, 0)``
(:func:`kipode.likelihood.translation_grid`) around ``t_est = cam_1_R_world @ world_t_prior +
cam_1_t_world``, mapped to the world by ``cam_1_R_world^T (t - cam_1_t_world)``. With one view this
is exactly the single-view grid, so :func:`fused_rotation_distribution` of one view is
:func:`kipode.distribution.rotation_distribution` (it runs the same separable kernel,
:func:`kipode.likelihood.grid_log_likelihood`); with several views every pose of the grid is
scored by every view (the other cameras see the grid obliquely, so the separable kernel does not
apply). By default the grid samples no depth, as for one view; ``depth_steps = D > 1`` repeats the
image-plane grid at ``D`` depths along the first camera's axis (a ``T x T x D`` box): a depth error in
the first camera is a sideways shift in the others, which a second view sees and the image-plane
grid alone cannot absorb.

Normalisation is :mod:`kipode.distribution`'s: masses normalised in log space over all
``M * D * T**2`` poses, the rotation marginal summed over translations, log densities w.r.t. the SO(3)
measure of volume ``pi**2`` (:meth:`RotationDistribution.from_log_density`); the translation
marginal sums over rotations (:func:`fused_translation_marginal`), and its mean is the views' own
estimate of the position (:func:`fused_position`, a coarse first pass on which a fine grid can be
centred). Coarse-to-fine is
:func:`refined_fused_rotation_distribution`, the loop of
:func:`kipode.distribution.refined_rotation_distribution` with the fused score.

Real data. LM-O's test images are views of one static scene: the camera's motion between two
images follows from any object's ground-truth poses, ``cam_2_T_cam_1 = cam_2_T_obj @ inv(cam_1_T_obj)``
(:func:`camera_poses_from_object`, :func:`views_from_bop_poses`; world := camera 1). On a robot
it comes from the arm's kinematics.

The next best view (:func:`expected_information_gain`, :func:`information_gains`,
:func:`choose_next_view`). A candidate camera's heatmaps are predicted from the current belief:
rotations are drawn from the fused distribution, the keypoints projected into the candidate's crop
at the world position ``world_t``, and Gaussian heatmaps of the network's width ``sigma_px`` put
at the projections (:func:`kipode.data.crops.gaussian_log_heatmaps`; the width of the views seen so
far is one choice, e.g. :func:`kipode.multiview_lab.entropy_width_px`, the Gaussian as uncertain as
their heatmaps: a network's heatmaps are wider than its training targets). The gain of a candidate is
the mutual information between the rotation and its heatmaps, ``E_y[KL(p(R | views, y) || p(R |
views))]``, estimated over those draws (each term a KL, so the estimate is ``>= 0``). The
candidate's image is not needed. The model's limits, by design: the translation is held at
``world_t``, and the predicted heatmaps are unimodal (a camera from which the object looks
symmetric is predicted to resolve the symmetry; pass heatmaps that know better to
:func:`fused_rotation_distribution` to check a particular view).

The width can also depend on the keypoint and the candidate's viewpoint
(:class:`kipode.viewpoints.ViewpointWidths`): a network sees some sides of an object better than others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from kipode._checks import as_tensor, check_finite, check_shape, flatten_batch_dims, is_positive_int
from kipode.approximations import Approximation, CropContext, parse_approximation
from kipode.camera import check_intrinsics, project, transform_points
from kipode.data.crops import check_sigma, gaussian_log_heatmaps
from kipode.distribution import RotationDistribution, refine_by_score
from kipode.likelihood import (
    COUPLED,
    check_log_heatmaps,
    grid_log_likelihood,
    pose_log_likelihood,
    translation_grid,
    translation_offsets,
)
from kipode.so3 import check_recursion, grid_size, healpix_grid, project_to_so3
from kipode.viewpoints import ViewpointWidths, viewing_directions

__all__ = [
    "View",
    "ROTATION_ATOL",
    "pose_in_camera",
    "pose_in_world",
    "world_translation_grid",
    "fused_log_likelihood",
    "fused_rotation_distribution",
    "refined_fused_rotation_distribution",
    "fused_translation_marginal",
    "fused_position",
    "camera_poses_from_object",
    "views_from_bop_poses",
    "expected_information_gain",
    "information_gains",
    "choose_next_view",
]

#: The largest ``|R R^T - I|`` (and ``|det R - 1|``) a camera rotation may have. Real annotations are
#: rounded further (LM-O: about 1e-2): :func:`camera_poses_from_object` projects them onto SO(3).
ROTATION_ATOL = 1e-4

_LOOKUPS = 1 << 20  # look-ups per chunk of the general (non-separable) path: bounded memory


# --------------------------------------------------------------------------- validation


def _rotation(R, name: str) -> torch.Tensor:
    """``R`` as a floating ``(3, 3)`` tensor, checked to be a rotation (not a reflection)."""
    R = as_tensor(R, name)
    if not R.is_floating_point():
        R = R.to(torch.get_default_dtype())
    check_shape(R, (3, 3), name)
    check_finite(R, name)
    R64 = R.to(torch.float64)
    ortho = float((R64 @ R64.T - torch.eye(3, dtype=torch.float64, device=R.device)).abs().max())
    det = float(torch.linalg.det(R64))
    if ortho > ROTATION_ATOL or abs(det - 1.0) > ROTATION_ATOL:
        raise ValueError(f"{name}: is not a rotation (max |R R^T - I| = {ortho:.2g}, det = {det:.4g}; "
                         f"expected both within {ROTATION_ATOL:g} of a rotation's); project a rounded "
                         "annotation with kipode.so3.project_to_so3")
    return R


def _vector3(t, name: str) -> torch.Tensor:
    t = as_tensor(t, name)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    check_shape(t, (3,), name)
    check_finite(t, name)
    return t


@dataclass(frozen=True, eq=False)
class View:
    """One calibrated view of the object: its crop's heatmaps, the crop camera and the camera's pose.

    Attributes:
        log_heatmaps: ``(N, r, r)`` log-softmax heatmaps of the view's crop, ``[i, v, u]``.
        K: ``(3, 3)`` intrinsics of the crop (pixels).
        cam_R_world: ``(3, 3)`` the camera's rotation: ``x_cam = cam_R_world @ x_world + cam_t_world``.
        cam_t_world: ``(3,)`` the camera's translation, metres.
        context: the crop's :class:`~kipode.approximations.CropContext` for a per-crop rule
            (``None``: the heatmaps, keypoints and ``K``, as for one view).
        approx: this view's approximation (an :class:`~kipode.approximations.Approximation` or a
            spelling :func:`~kipode.approximations.parse_approximation` reads); ``None``: the one
            the fusing function is given.

    Raises:
        ValueError: naming the field: heatmaps that are not log-softmax ``(N, r, r)``, a bad ``K``,
            a ``cam_R_world`` that is not a rotation, a ``cam_t_world`` not ``(3,)`` and finite.

    Example:
        >>> h = torch.full((2, 4, 4), -torch.log(torch.tensor(16.0)))
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> v = View(h, K, torch.eye(3), torch.zeros(3))
        >>> v.n_keypoints, v.r
        (2, 4)
    """

    log_heatmaps: torch.Tensor
    K: torch.Tensor
    cam_R_world: torch.Tensor
    cam_t_world: torch.Tensor
    context: CropContext | None = None
    approx: Approximation | None = None

    def __post_init__(self):
        h = check_log_heatmaps(self.log_heatmaps, "log_heatmaps")
        K = as_tensor(self.K, "K")
        if not K.is_floating_point():
            K = K.to(torch.get_default_dtype())
        check_shape(K, (3, 3), "K")
        check_intrinsics(K, "K")
        object.__setattr__(self, "log_heatmaps", h)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "cam_R_world", _rotation(self.cam_R_world, "cam_R_world"))
        object.__setattr__(self, "cam_t_world", _vector3(self.cam_t_world, "cam_t_world"))
        if self.context is not None and not isinstance(self.context, CropContext):
            raise ValueError(f"context: expected a kipode.approximations.CropContext or None, got "
                             f"{type(self.context).__name__}")
        if self.approx is not None:
            object.__setattr__(self, "approx", parse_approximation(self.approx))

    @property
    def n_keypoints(self) -> int:
        """``N``."""
        return int(self.log_heatmaps.shape[0])

    @property
    def r(self) -> int:
        """The crop side in pixels."""
        return int(self.log_heatmaps.shape[-1])

    def __repr__(self) -> str:
        return (f"View(N={self.n_keypoints}, r={self.r}, camera at "
                f"{[round(float(x), 4) for x in self.camera_centre()]} m)")

    def camera_centre(self) -> torch.Tensor:
        """The camera's centre in the world, ``-cam_R_world^T cam_t_world``, ``(3,)`` metres."""
        return -(self.cam_R_world.T @ self.cam_t_world)


def _check_views(views, keypoints) -> tuple[list[View], torch.Tensor, torch.dtype, torch.device]:
    """The views as a list (at least one, every one a :class:`View` with ``N`` heatmaps) and the keypoints
    ``(N, 3)`` in the working dtype (the views' heatmaps' dtypes promoted) on the first view's device."""
    if isinstance(views, View):
        views = [views]
    if not isinstance(views, Sequence) or isinstance(views, (str, bytes)):
        raise ValueError(f"views: expected a sequence of kipode.multiview.View, got {type(views).__name__}")
    views = list(views)
    if not views:
        raise ValueError("views: empty; fuse at least one View")
    for k, v in enumerate(views):
        if not isinstance(v, View):
            raise ValueError(f"views[{k}]: expected a kipode.multiview.View, got {type(v).__name__}")
    dtype, device = views[0].log_heatmaps.dtype, views[0].log_heatmaps.device
    for v in views[1:]:
        dtype = torch.promote_types(dtype, v.log_heatmaps.dtype)
    kp = as_tensor(keypoints, "keypoints", dtype=dtype, device=device)
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    for k, v in enumerate(views):
        if v.n_keypoints != kp.shape[0]:
            raise ValueError(f"views[{k}].log_heatmaps: has {v.n_keypoints} channels but keypoints has "
                             f"{kp.shape[0]} rows; every view needs one heatmap per keypoint "
                             f"(N = {kp.shape[0]})")
    return views, kp, dtype, device


def _camera(view: View, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    return view.cam_R_world.to(dtype=dtype, device=device), view.cam_t_world.to(dtype=dtype, device=device)


# --------------------------------------------------------------------------- frames


def pose_in_camera(view: View, world_R_obj, world_t_obj) -> tuple[torch.Tensor, torch.Tensor]:
    """The object's pose as ``view``'s camera sees it: ``cam_T_obj = cam_T_world @ world_T_obj``.

    Args:
        view: a :class:`View` (its ``cam_R_world``, ``cam_t_world``).
        world_R_obj: ``(*, 3, 3)`` object-to-world rotations.
        world_t_obj: ``(*, 3)`` object positions in the world, metres (batch dims broadcast against
            ``world_R_obj``'s).

    Returns:
        ``(cam_R_obj (*, 3, 3), cam_t_obj (*, 3))``: ``cam_R_world @ world_R_obj`` and
        ``cam_R_world @ world_t_obj + cam_t_world``, in the inputs' dtype.

    Example:
        >>> h = torch.full((1, 2, 2), -torch.log(torch.tensor(4.0)))
        >>> K = torch.tensor([[10.0, 0.0, 0.5], [0.0, 10.0, 0.5], [0.0, 0.0, 1.0]])
        >>> v = View(h, K, torch.eye(3), torch.tensor([0.0, 0.0, 1.0]))
        >>> pose_in_camera(v, torch.eye(3), torch.tensor([0.1, 0.0, 0.0]))[1]
        tensor([0.1000, 0.0000, 1.0000])
    """
    if not isinstance(view, View):
        raise ValueError(f"view: expected a kipode.multiview.View, got {type(view).__name__}")
    R = as_tensor(world_R_obj, "world_R_obj")
    t = as_tensor(world_t_obj, "world_t_obj")
    check_shape(R, ("*", 3, 3), "world_R_obj")
    check_shape(t, ("*", 3), "world_t_obj")
    dtype = torch.promote_types(R.dtype, t.dtype) if R.is_floating_point() else torch.get_default_dtype()
    R, t = R.to(dtype), t.to(dtype=dtype, device=R.device)
    cam_R_world, cam_t_world = _camera(view, dtype, R.device)
    return cam_R_world @ R, t @ cam_R_world.T + cam_t_world


def pose_in_world(view: View, cam_R_obj, cam_t_obj) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of :func:`pose_in_camera`: ``world_T_obj = inv(cam_T_world) @ cam_T_obj``.

    Args:
        view: a :class:`View`.
        cam_R_obj: ``(*, 3, 3)`` object-to-camera rotations.
        cam_t_obj: ``(*, 3)`` object positions in the camera, metres.

    Returns:
        ``(world_R_obj (*, 3, 3), world_t_obj (*, 3))``: ``cam_R_world^T @ cam_R_obj`` and
        ``cam_R_world^T @ (cam_t_obj - cam_t_world)``.
    """
    if not isinstance(view, View):
        raise ValueError(f"view: expected a kipode.multiview.View, got {type(view).__name__}")
    R = as_tensor(cam_R_obj, "cam_R_obj")
    t = as_tensor(cam_t_obj, "cam_t_obj")
    check_shape(R, ("*", 3, 3), "cam_R_obj")
    check_shape(t, ("*", 3), "cam_t_obj")
    dtype = torch.promote_types(R.dtype, t.dtype) if R.is_floating_point() else torch.get_default_dtype()
    R, t = R.to(dtype), t.to(dtype=dtype, device=R.device)
    cam_R_world, cam_t_world = _camera(view, dtype, R.device)
    return cam_R_world.T @ R, (t - cam_t_world) @ cam_R_world  # row vectors: x @ R = (R^T x)^T


def world_translation_grid(views, world_t_prior, translation_steps: int = 11,
                           translation_extent: float = 0.010, depth_steps: int = 1,
                           depth_extent: float | None = None) -> torch.Tensor:
    """The fused translation grid: the first view's image-plane grid, in the world frame, at each depth.

    ``t_est = cam_1_R_world @ world_t_prior + cam_1_t_world`` is the prior position in the first
    camera; :func:`kipode.likelihood.translation_grid` ``(t_est + (0, 0, dz), translation_steps,
    translation_extent)`` is that camera's ``T x T`` grid ``t_est + (dx, dy, dz)`` at each of the
    ``D = depth_steps`` depth offsets ``dz`` (:func:`kipode.likelihood.translation_offsets` over
    ``depth_extent``: one step is ``dz = 0``); each point is mapped back by ``cam_1_R_world^T (t -
    cam_1_t_world)``. With the first camera at the world's origin (identity, zero) and one depth
    step it is the single-view grid around ``world_t_prior``, exactly. The depth steps are for
    several views: one camera barely sees a depth error, another camera sees it as a sideways shift.

    Args:
        views: a sequence of :class:`View` (only the first one's camera is read).
        world_t_prior: ``(3,)`` the prior object position in the world, metres.
        translation_steps: ``T``, points per image axis.
        translation_extent: the grid's side, metres.
        depth_steps: ``D``, points along the first camera's optical axis (1: the prior's depth only).
        depth_extent: the grid's depth, metres (default ``translation_extent``: a cube).

    Returns:
        ``(D * T**2, 3)`` world positions, metres; row ``d * T**2 + l * T + k`` has ``dz =
        depth_offsets[d]``, ``dy = offsets[l]``, ``dx = offsets[k]`` in the first camera.

    Example:
        >>> h = torch.full((1, 2, 2), -torch.log(torch.tensor(4.0)))
        >>> K = torch.tensor([[10.0, 0.0, 0.5], [0.0, 10.0, 0.5], [0.0, 0.0, 1.0]])
        >>> v = View(h, K, torch.eye(3), torch.zeros(3))
        >>> g = world_translation_grid([v], torch.tensor([0.0, 0.0, 1.0]), 3, 0.002, depth_steps=3)
        >>> g.shape, g[:, 2].unique().tolist()
        (torch.Size([27, 3]), [0.9990000128746033, 1.0, 1.0010000467300415])
    """
    if isinstance(views, View):
        views = [views]
    if not isinstance(views, Sequence) or not views or not isinstance(views[0], View):
        raise ValueError("views: expected a non-empty sequence of kipode.multiview.View")
    t0 = _vector3(world_t_prior, "world_t_prior")
    cam_R_world, cam_t_world = _camera(views[0], t0.dtype, t0.device)
    t_est = cam_R_world @ t0 + cam_t_world  # (3,) the prior in the first camera
    cam_t = torch.cat([translation_grid(t_est + dz, translation_steps, translation_extent)
                       for dz in _depth_offsets(t_est, depth_steps, depth_extent, translation_extent)])
    return (cam_t - cam_t_world) @ cam_R_world  # (D * T**2, 3): cam_R_world^T (t - cam_t_world), as rows


def _depth_offsets(t_est: torch.Tensor, depth_steps, depth_extent, translation_extent) -> list[torch.Tensor]:
    """The ``D`` offsets ``(0, 0, dz)`` ``(3,)`` of the depth grid, in ``t_est``'s dtype."""
    if not is_positive_int(depth_steps):
        raise ValueError(f"depth_steps: must be a positive int (1: no depth grid), got {depth_steps!r}")
    extent = translation_extent if depth_extent is None else depth_extent
    try:
        dz = translation_offsets(depth_steps, extent, dtype=t_est.dtype, device=t_est.device)  # (D,)
    except ValueError as err:
        raise ValueError(f"depth_extent: must be a finite number >= 0 (metres), got {extent!r}") from err
    unit = torch.zeros(3, dtype=t_est.dtype, device=t_est.device)
    unit[2] = 1.0
    return [z * unit for z in dz]


# --------------------------------------------------------------------------- fusion


def _view_table(view: View, k: int, kp, cam_R, cam_t, approx, interpolation) -> torch.Tensor:
    """``L_k`` ``(B, T)`` of one view: camera-frame rotations ``(B, 3, 3)`` times translations ``(T, 3)``."""
    B, T, n = cam_R.shape[0], cam_t.shape[0], kp.shape[0]
    approx_k = approx if view.approx is None else view.approx
    chunk = max(1, _LOOKUPS // max(1, n * T))
    out = []
    try:
        for b0 in range(0, B, chunk):
            out.append(pose_log_likelihood(view.log_heatmaps, kp, cam_R[b0:b0 + chunk, None], cam_t[None],
                                           view.K, approx_k, interpolation, context=view.context))  # (m, T)
    except ValueError as err:
        raise ValueError(f"views[{k}]: {err}") from err
    return torch.cat(out) if out else cam_R.new_zeros(0, T)


def fused_log_likelihood(views, keypoints, world_R_obj, world_t_obj, approx: Approximation = COUPLED, *,
                         interpolation="bilinear") -> torch.Tensor:
    """``sum_k log L_k(cam_k_T_world @ world_T_obj)`` for every rotation times every translation.

    Each view's term is :func:`kipode.likelihood.pose_log_likelihood` of its heatmaps at
    ``cam_R_obj = cam_R_world @ world_R_obj``, ``cam_t_obj = cam_R_world @ world_t_obj +
    cam_t_world``, with the view's own approximation where it has one, else ``approx``.

    Args:
        views: a sequence of :class:`View` (or one), all with ``N`` heatmaps.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        world_R_obj: ``(*R, 3, 3)`` object-to-world rotations.
        world_t_obj: ``(*T, 3)`` object positions in the world, metres.
        approx: the approximation of views without their own (default Eq. 6), or a spelling.
        interpolation: ``"bilinear"`` or ``"nearest"`` heatmap look-ups.

    Returns:
        ``(*R, *T)`` unnormalised log-likelihoods (nats): every rotation with every translation,
        in the views' dtype.

    Raises:
        ValueError: naming ``views``, ``keypoints``, ``world_R_obj`` or ``world_t_obj``; a pose that
            puts a keypoint at or behind a camera names the view (``views[k]``).

    Example:
        >>> h = torch.full((2, 4, 4), -torch.log(torch.tensor(16.0)))
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> v = View(h, K, torch.eye(3), torch.zeros(3))
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> ll = fused_log_likelihood([v, v], kp, torch.eye(3).expand(5, 3, 3), torch.tensor([[0.0, 0, 1]]))
        >>> ll.shape, round(float(ll[0, 0]), 4)  # two uniform views, coupled: 2 * -log(16)
        (torch.Size([5, 1]), -5.5452)
    """
    views, kp, dtype, device = _check_views(views, keypoints)
    approx = parse_approximation(approx)
    R = as_tensor(world_R_obj, "world_R_obj")
    t = as_tensor(world_t_obj, "world_t_obj")
    check_shape(R, ("*", 3, 3), "world_R_obj")
    check_shape(t, ("*", 3), "world_t_obj")
    R, t = R.to(dtype=dtype, device=device), t.to(dtype=dtype, device=device)
    check_finite(R, "world_R_obj")
    check_finite(t, "world_t_obj")
    Rf, batch_R = flatten_batch_dims(R, end_dim=-3)  # (B, 3, 3)
    tf, batch_t = flatten_batch_dims(t, end_dim=-2)  # (T, 3)
    total = torch.zeros(Rf.shape[0], tf.shape[0], dtype=dtype, device=device)
    for k, view in enumerate(views):
        cam_R_world, cam_t_world = _camera(view, dtype, device)
        cam_R = cam_R_world @ Rf  # (B, 3, 3)
        cam_t = tf @ cam_R_world.T + cam_t_world  # (T, 3)
        total = total + _view_table(view, k, kp, cam_R, cam_t, approx, interpolation).to(dtype)
    return total.reshape((*batch_R, *batch_t))  # a tuple: both batches may be empty


def _rotation_marginal(views, kp, rotations, world_t_prior, tgrid, approx, interpolation, chunk_size,
                       compile) -> torch.Tensor:
    """``log sum_t exp(fused log-likelihood)`` ``(B,)`` at world rotations ``(B, 3, 3)`` over the fused grid.

    ``tgrid`` is ``(translation_steps, translation_extent, depth_steps, depth_extent)``. One view: its
    camera's image-plane grid at each depth is the fused grid, so the separable kernel of
    :func:`kipode.likelihood.grid_log_likelihood` runs once per depth (bitwise the single-view values
    when the camera is the world's origin and there is one depth). Several: every pose is scored by
    every view.
    """
    steps, extent, depth_steps, depth_extent = tgrid
    if len(views) == 1:
        view = views[0]
        dtype, device = kp.dtype, kp.device
        cam_R_world, cam_t_world = _camera(view, dtype, device)
        t0 = _vector3(world_t_prior, "world_t_prior").to(dtype=dtype, device=device)
        t_est = cam_R_world @ t0 + cam_t_world  # (3,)
        approx_k = approx if view.approx is None else view.approx
        per_depth = [grid_log_likelihood(view.log_heatmaps, kp, cam_R_world @ rotations, t_est + dz, view.K,
                                         steps, extent, approx_k, interpolation, context=view.context,
                                         chunk_size=chunk_size, compile=compile)
                     for dz in _depth_offsets(t_est, depth_steps, depth_extent, extent)]  # D x (B,)
        return per_depth[0] if len(per_depth) == 1 else torch.logsumexp(torch.stack(per_depth, -1), -1)
    world_t = world_translation_grid(views, world_t_prior, steps, extent, depth_steps,
                                     depth_extent)  # (D T^2, 3)
    table = fused_log_likelihood(views, kp, rotations, world_t, approx,
                                 interpolation=interpolation)  # (B, D T^2)
    return torch.logsumexp(table, -1)


def fused_rotation_distribution(views, keypoints, world_t_prior, recursion: int = 3,
                                translation_steps: int = 11, translation_extent: float = 0.010,
                                approx: Approximation = COUPLED, *, depth_steps: int = 1,
                                depth_extent: float | None = None, interpolation="bilinear",
                                chunk_size: int | None = None,
                                compile: bool | None = None) -> RotationDistribution:
    """The fused distribution of ``world_R_obj`` on the HEALPix grid, the translation marginalised.

    Every pose of the rotation grid times :func:`world_translation_grid` gets
    :func:`fused_log_likelihood`; masses are normalised over all poses and summed over the
    translations, as :func:`kipode.distribution.rotation_distribution` does for one view. With one
    view whose camera is the world's origin (``cam_R_world`` the identity, ``cam_t_world`` zero)
    and one depth step the result *is* ``rotation_distribution(h, keypoints, K, world_t_prior, ...)``
    (same kernel, same grid); with one view anywhere it is that view's distribution carried into the
    world. The translations are summed out, so the result is a density over rotations alone, whatever
    the translation grid (its log densities w.r.t. the SO(3) measure of volume ``pi**2``).

    Args:
        views: a sequence of :class:`View` (or one), all with ``N`` heatmaps.
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        world_t_prior: ``(3,)`` the prior object position in the world (the grid's centre), metres.
        recursion: HEALPix recursion of the rotation grid (``72 * 8**s`` rotations).
        translation_steps: ``T``, translation points per image axis of the first camera (11 in the paper).
        translation_extent: the translation grid's side, metres (0.010 in the paper).
        approx: the approximation of views without their own (default Eq. 6), or a spelling.
        depth_steps: ``D``, translation points along the first camera's optical axis (1: the prior's
            depth, as for one view; several views see a depth error as sideways shifts).
        depth_extent: the depth grid's extent, metres (default ``translation_extent``).
        interpolation: ``"bilinear"`` or ``"nearest"``.
        chunk_size, compile: passed to :func:`kipode.likelihood.grid_log_likelihood` (one view only;
            several views run the chunked eager look-ups of :func:`fused_log_likelihood`).

    Returns:
        A :class:`~kipode.distribution.RotationDistribution` over ``world_R_obj`` on
        ``healpix_grid(recursion)``, in the views' dtype.

    Cost: one view as one crop per depth step; several views score all ``M * D * T**2`` poses once
    per view (recursion 3 with 11 x 11 translations: 4.5 M poses, 71 M look-ups of 16 keypoints per
    view and depth step).
    """
    s = check_recursion(recursion)
    views, kp, dtype, device = _check_views(views, keypoints)
    approx = parse_approximation(approx)
    grid = healpix_grid(s, dtype=dtype, device=device)
    ll = _rotation_marginal(views, kp, grid, world_t_prior,
                            (translation_steps, translation_extent, depth_steps, depth_extent), approx,
                            interpolation, chunk_size, compile)
    return RotationDistribution.from_log_density(s, ll.to(dtype))


def refined_fused_rotation_distribution(views, keypoints, world_t_prior, recursion: int = 5,
                                        coarse_recursion: int = 3, keep: int | None = None,
                                        translation_steps: int = 11, translation_extent: float = 0.010,
                                        approx: Approximation = COUPLED, *, depth_steps: int = 1,
                                        depth_extent: float | None = None, interpolation="bilinear",
                                        chunk_size: int | None = None,
                                        compile: bool | None = None) -> RotationDistribution:
    """Coarse-to-fine fusion: :func:`kipode.distribution.refined_rotation_distribution` with the fused score.

    ``coarse_recursion`` is scored densely; at each level the ``keep`` cells of most mass among those
    just scored are split into their 8 children (``8i .. 8i+7``) at the next level, down to
    ``recursion``. Refined cells carry their own density, cells not refined their coarse level's;
    masses (density times each cell's own volume ``pi**2 / (72 * 8**level)``) are normalised over the
    partition. With one view at the world's origin it equals the single-view refined distribution.

    Args:
        views, keypoints, world_t_prior, translation_steps, translation_extent, approx, depth_steps,
            depth_extent, interpolation, chunk_size, compile: as for :func:`fused_rotation_distribution`.
        recursion: the finest level.
        coarse_recursion: the densely scored level, ``<= recursion``.
        keep: cells refined per level (default ``72 * 8**coarse_recursion // 8``).

    Returns:
        A :class:`~kipode.distribution.RotationDistribution` with ``recursion=None`` and ``levels``,
        ``cells`` set.
    """
    hi = check_recursion(recursion)
    lo = check_recursion(coarse_recursion, "coarse_recursion")
    if lo > hi:
        raise ValueError(f"coarse_recursion: must be <= recursion ({hi}), got {lo}")
    keep = grid_size(lo) // 8 if keep is None else keep
    if not is_positive_int(keep):
        raise ValueError(f"keep: must be a positive int (cells refined per level), got {keep!r}")
    views, kp, dtype, device = _check_views(views, keypoints)
    approx = parse_approximation(approx)

    def score(rotations):  # (m, 3, 3) -> (m,)
        return _rotation_marginal(views, kp, rotations, world_t_prior,
                                  (translation_steps, translation_extent, depth_steps, depth_extent), approx,
                                  interpolation, chunk_size, compile)

    return refine_by_score(score, recursion=hi, coarse_recursion=lo, keep=keep, dtype=dtype, device=device)


def fused_translation_marginal(views, keypoints, world_t_prior, recursion: int = 3,
                               translation_steps: int = 11, translation_extent: float = 0.010,
                               approx: Approximation = COUPLED, *, depth_steps: int = 1,
                               depth_extent: float | None = None,
                               interpolation="bilinear") -> tuple[torch.Tensor, torch.Tensor]:
    """The fused distribution's translation marginal on :func:`world_translation_grid`.

    ``P(t) = sum_R P(R, t)`` over the HEALPix rotations (cells of equal volume), the masses normalised
    over all ``M * D * T**2`` poses, as for :func:`fused_rotation_distribution`.

    Args:
        views, keypoints, world_t_prior, recursion, translation_steps, translation_extent, approx,
            depth_steps, depth_extent, interpolation: as for :func:`fused_rotation_distribution`.

    Returns:
        ``(world_t (D * T**2, 3), log_mass (D * T**2,))``: the grid's world positions (metres) and the log of
        their masses, which sum to 1 (float64 masses; ``world_t`` in the views' dtype).
    """
    s = check_recursion(recursion)
    views, kp, dtype, device = _check_views(views, keypoints)
    world_t = world_translation_grid(views, world_t_prior, translation_steps, translation_extent, depth_steps,
                                     depth_extent).to(dtype)
    table = fused_log_likelihood(views, kp, healpix_grid(s, dtype=dtype, device=device), world_t, approx,
                                 interpolation=interpolation)  # (M, D T^2)
    log_mass = torch.log_softmax(torch.logsumexp(table.to(torch.float64), 0), 0)  # (D T^2,)
    return world_t, log_mass


def fused_position(views, keypoints, world_t_prior, recursion: int = 1, translation_steps: int = 11,
                   translation_extent: float = 0.010, approx: Approximation = COUPLED, *,
                   depth_steps: int = 5, depth_extent: float | None = None,
                   interpolation="bilinear") -> torch.Tensor:
    """The views' own estimate of the object's position: the mean of a coarse fused translation marginal.

    A first pass of coarse-to-fine in translation. :func:`fused_translation_marginal` on a coarse
    rotation grid (``recursion``, default 1: 576 cells) times a 3-D box around ``world_t_prior``
    (``translation_steps`` per image axis, ``depth_steps`` along the first camera's axis); its mean
    ``sum_t P(t) t`` is a position between the grid's points. Several views pin the position down
    better than any one view's estimate (each view sees the others' depth as a sideways shift), so
    the fine grid is centred here instead of at the prior. Only the views' heatmaps are read.

    Args:
        views, keypoints, world_t_prior, translation_steps, translation_extent, approx, depth_steps,
            depth_extent, interpolation: as for :func:`fused_translation_marginal`.
        recursion: the coarse rotation grid's HEALPix level.

    Returns:
        ``(3,)`` world position, metres, in ``world_t_prior``'s floating dtype.

    Example:
        >>> h = torch.full((2, 4, 4), -torch.log(torch.tensor(16.0)))
        >>> K = torch.tensor([[100.0, 0.0, 1.5], [0.0, 100.0, 1.5], [0.0, 0.0, 1.0]])
        >>> kp = torch.tensor([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]])
        >>> v = View(h, K, torch.eye(3), torch.zeros(3))  # a view that sees nothing: the grid's centre
        >>> [round(x, 6) for x in fused_position([v], kp, torch.tensor([0.0, 0.0, 1.0]), 0, 3).tolist()]
        [0.0, 0.0, 1.0]
    """
    world_t, log_mass = fused_translation_marginal(views, keypoints, world_t_prior, recursion,
                                                   translation_steps, translation_extent, approx,
                                                   depth_steps=depth_steps, depth_extent=depth_extent,
                                                   interpolation=interpolation)
    mean = (log_mass.exp()[:, None] * world_t.to(torch.float64)).sum(0)  # (3,)
    t0 = as_tensor(world_t_prior, "world_t_prior")
    return mean.to(t0.dtype if t0.is_floating_point() else world_t.dtype)


# --------------------------------------------------------------------------- real data: LM-O's poses


def camera_poses_from_object(cam_R_obj, cam_t_obj) -> tuple[torch.Tensor, torch.Tensor]:
    """The cameras' poses from one static object's ground truth in ``V`` images; world := camera 1.

    ``cam_k_T_world = cam_k_T_obj @ inv(cam_1_T_obj)``: ``cam_R_world = cam_k_R_obj @ cam_1_R_obj^T``,
    ``cam_t_world = cam_k_t_obj - cam_R_world @ cam_1_t_obj``. The first camera gets exactly the
    identity and zero. Rounded annotations (LM-O's ``|R R^T - I|`` reaches 1e-2) are projected onto
    SO(3) first (:func:`kipode.so3.project_to_so3`).

    Args:
        cam_R_obj: ``(V, 3, 3)`` the object's rotation in each image (BOP's ``cam_R_m2c``), V >= 1.
        cam_t_obj: ``(V, 3)`` its translation in each image, metres (BOP's ``cam_t_m2c`` / 1000).

    Returns:
        ``(cam_R_world (V, 3, 3), cam_t_world (V, 3))``, float64 for float64 input.

    Example:
        >>> Rz = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
        >>> R = torch.stack([torch.eye(3, dtype=torch.float64), Rz])  # camera 2 turned a quarter about z
        >>> t = torch.tensor([[0.0, 0, 1], [0.1, 0, 1]], dtype=torch.float64)  # and the object 10 cm aside
        >>> cam_R_world, cam_t_world = camera_poses_from_object(R, t)
        >>> bool(torch.allclose(cam_R_world[1], Rz)), [round(x, 6) for x in cam_t_world[1].tolist()]
        (True, [0.1, 0.0, 0.0])
    """
    R = as_tensor(cam_R_obj, "cam_R_obj")
    if not R.is_floating_point():
        R = R.to(torch.get_default_dtype())
    t = as_tensor(cam_t_obj, "cam_t_obj", dtype=R.dtype, device=R.device)
    check_shape(R, (None, 3, 3), "cam_R_obj")
    check_shape(t, (R.shape[0], 3), "cam_t_obj")
    if R.shape[0] == 0:
        raise ValueError("cam_R_obj: empty; give the object's pose in at least one image")
    check_finite(R, "cam_R_obj")
    check_finite(t, "cam_t_obj")
    R = project_to_so3(R)  # real annotations are rounded
    cam_R_world = R @ R[0].T  # (V, 3, 3)
    cam_t_world = t - (cam_R_world @ t[0][:, None])[..., 0]  # (V, 3)
    cam_R_world[0] = torch.eye(3, dtype=R.dtype, device=R.device)
    cam_t_world[0] = 0.0
    return cam_R_world, cam_t_world


def views_from_bop_poses(log_heatmaps, K, cam_R_obj, cam_t_obj, *, approx=None, contexts=None) -> list[View]:
    """Views of a static scene with the camera motion read from one object's ground truth; world := camera 1.

    The reference object (whose poses give the motion, :func:`camera_poses_from_object`) need not be
    the object the heatmaps are of: on LM-O any annotated object fixes the cameras, and another is
    estimated in the world (camera 1's) frame.

    Args:
        log_heatmaps: a sequence of ``V`` heatmaps ``(N, r, r)``, one crop per image.
        K: a sequence of ``V`` crop intrinsics ``(3, 3)``, or ``(V, 3, 3)``.
        cam_R_obj: ``(V, 3, 3)`` the reference object's rotation in each image.
        cam_t_obj: ``(V, 3)`` its translation in each image, metres.
        approx: one approximation for every view, or ``None`` (the fusing function's).
        contexts: a sequence of ``V`` :class:`~kipode.approximations.CropContext` (or ``None``).

    Returns:
        ``V`` :class:`View` objects.
    """
    cam_R_world, cam_t_world = camera_poses_from_object(cam_R_obj, cam_t_obj)
    V = cam_R_world.shape[0]
    for name, seq in (("log_heatmaps", log_heatmaps), ("K", K), ("contexts", contexts)):
        if seq is not None and len(seq) != V:
            raise ValueError(f"{name}: expected one per image ({V}, from cam_R_obj), got {len(seq)}")
    contexts = [None] * V if contexts is None else list(contexts)
    return [View(log_heatmaps[k], K[k], cam_R_world[k], cam_t_world[k], contexts[k], approx)
            for k in range(V)]


# --------------------------------------------------------------------------- the next best view


def _check_belief(fused) -> RotationDistribution:
    if not isinstance(fused, RotationDistribution):
        raise ValueError("fused: expected a kipode.distribution.RotationDistribution, got "
                         f"{type(fused).__name__}")
    return fused


def _candidate(K, cam_R_world, cam_t_world, where: str):
    K = as_tensor(K, f"{where}K")
    if not K.is_floating_point():
        K = K.to(torch.get_default_dtype())
    check_shape(K, (3, 3), f"{where}K")
    check_intrinsics(K, f"{where}K")
    return K, _rotation(cam_R_world, f"{where}cam_R_world"), _vector3(cam_t_world, f"{where}cam_t_world")


def _gain(fused, kp, world_R_samples, world_t, K, cam_R_world, cam_t_world, sigma_px, size, approx,
          interpolation, where) -> torch.Tensor:
    """The mean over the samples of ``KL(posterior || prior)`` for one candidate camera (float64, 0-d)."""
    dtype = kp.dtype
    cam_R_world, cam_t_world, K = cam_R_world.to(dtype), cam_t_world.to(dtype), K.to(dtype)
    cam_t = cam_R_world @ world_t + cam_t_world  # (3,)
    try:
        uv = project(transform_points(cam_R_world @ world_R_samples, cam_t, kp), K)  # (S, N, 2) crop pixels
    except ValueError as err:
        raise ValueError(f"{where}cam_R_world, {where}cam_t_world: the object is not in front of this "
                         f"camera ({err})") from err
    if isinstance(sigma_px, ViewpointWidths):  # each drawn pose's keypoints as wide as from its viewpoint
        sigma_px = sigma_px(viewing_directions(cam_R_world @ world_R_samples, cam_t.expand(len(uv), 3)))
    heatmaps = gaussian_log_heatmaps(uv, size, sigma_px)  # (S, N, r, r): the predicted network output
    cells = cam_R_world @ fused.grid.to(dtype)  # (M, 3, 3): every cell as the candidate sees it
    log_prior = torch.log(fused.mass.to(torch.float64))  # (M,); -inf: no mass
    alive = torch.isfinite(log_prior)
    gains = []
    for h in heatmaps:
        ll = pose_log_likelihood(h, kp, cells, cam_t, K, approx, interpolation)  # (M,)
        log_post = torch.log_softmax(log_prior + ll.to(torch.float64), 0)
        diff = (log_post - log_prior)[alive]
        gains.append((log_post[alive].exp() * diff).sum())
    return torch.stack(gains).mean().clamp(min=0.0)  # each term a KL >= 0; the clamp removes rounding


def _draws(fused, samples, generator) -> torch.Tensor:
    if not is_positive_int(samples):
        raise ValueError(f"samples: must be a positive int (poses drawn from fused), got {samples!r}")
    return fused.sample(int(samples), generator=generator)  # (S, 3, 3) world_R_obj


def _nbv_inputs(fused, keypoints, world_t, sigma_px, size):
    fused = _check_belief(fused)
    kp = as_tensor(keypoints, "keypoints")
    if not kp.is_floating_point():
        kp = kp.to(torch.get_default_dtype())
    kp = kp.to(torch.promote_types(kp.dtype, fused.grid.dtype))
    check_shape(kp, (None, 3), "keypoints")
    check_finite(kp, "keypoints")
    t = _vector3(world_t, "world_t").to(kp.dtype)
    if isinstance(sigma_px, ViewpointWidths):
        if sigma_px.n_keypoints != kp.shape[0]:
            raise ValueError(f"sigma_px: the ViewpointWidths has widths of {sigma_px.n_keypoints} keypoints, "
                             f"keypoints has {kp.shape[0]}")
    else:
        check_sigma(sigma_px, zero=False)
    if not is_positive_int(size) or size < 2:
        raise ValueError(f"size: must be an int >= 2 (the candidate crop's side, pixels), got {size!r}")
    return fused, kp, t


def expected_information_gain(fused, keypoints, candidate_K, candidate_cam_R_world, candidate_cam_t_world,
                              world_t, sigma_px: float | ViewpointWidths = 1.0, size: int = 64,
                              samples: int = 64, approx: Approximation = COUPLED, *, interpolation="bilinear",
                              generator: torch.Generator | None = None) -> torch.Tensor:
    """The expected information a candidate camera's view would add to the fused rotation distribution.

    ``samples`` rotations ``R_s`` are drawn from ``fused``; the keypoints of the pose ``(R_s,
    world_t)`` are projected into the candidate's crop and Gaussian heatmaps of ``sigma_px`` put at
    the projections (the predicted network output ``y_s``); the candidate's likelihood of every cell
    (:func:`kipode.likelihood.pose_log_likelihood` with ``approx``, translation held at ``world_t``)
    updates ``fused`` to the posterior ``p(R | y_s)``. The gain is the mean of
    ``KL(p(R | y_s) || fused)`` (nats), an estimate of the mutual information between the rotation
    and the candidate's heatmaps: ``>= 0``, about 0 for a candidate that sees nothing new (heatmaps
    far wider than the belief), largest where the belief is widest.

    Args:
        fused: the current :class:`~kipode.distribution.RotationDistribution` over ``world_R_obj``
            (any partition: a HEALPix level or a refined one).
        keypoints: ``(N, 3)`` object-frame keypoints, metres.
        candidate_K: ``(3, 3)`` the candidate crop's intrinsics (a crop that holds the object).
        candidate_cam_R_world: ``(3, 3)`` the candidate camera's rotation (``x_cam = R x_world + t``).
        candidate_cam_t_world: ``(3,)`` its translation, metres.
        world_t: ``(3,)`` the object's position in the world, metres.
        sigma_px: the heatmap model's width, pixels (the network's: 1 px targets, wider when trained),
            or a :class:`kipode.viewpoints.ViewpointWidths`: each keypoint as wide as the network's
            heatmaps were from the drawn pose's viewpoint.
        size: the candidate crop's side ``r``, pixels.
        samples: rotations drawn from ``fused``.
        approx: how the candidate's heatmaps are combined (default Eq. 6, as the fusion would).
        interpolation: ``"bilinear"`` or ``"nearest"``.
        generator: a ``torch.Generator`` for reproducible draws.

    Returns:
        A 0-d float64 tensor, nats, ``>= 0``.
    """
    fused, kp, t = _nbv_inputs(fused, keypoints, world_t, sigma_px, size)
    K, R, tc = _candidate(candidate_K, candidate_cam_R_world, candidate_cam_t_world, "candidate_")
    approx = parse_approximation(approx)
    draws = _draws(fused, samples, generator).to(kp.dtype)
    return _gain(fused, kp, draws, t, K, R, tc, sigma_px, size, approx, interpolation, "candidate_")


def information_gains(fused, keypoints, candidates, world_t, sigma_px: float | ViewpointWidths = 1.0,
                      size: int = 64, samples: int = 64, approx: Approximation = COUPLED, *,
                      interpolation="bilinear", generator: torch.Generator | None = None) -> torch.Tensor:
    """:func:`expected_information_gain` of each candidate camera, on one set of draws (paired).

    Args:
        candidates: a sequence of ``(K (3, 3), cam_R_world (3, 3), cam_t_world (3,))`` triples (a
            :class:`View` is read as its camera).
        fused, keypoints, world_t, sigma_px, size, samples, approx, interpolation, generator: as for
            :func:`expected_information_gain`; the same ``samples`` rotations serve every candidate,
            so differences between candidates are not sampling noise between draws.

    Returns:
        ``(C,)`` float64 gains, nats.
    """
    fused, kp, t = _nbv_inputs(fused, keypoints, world_t, sigma_px, size)
    if not isinstance(candidates, Sequence) or not len(candidates):
        raise ValueError("candidates: expected a non-empty sequence of (K, cam_R_world, cam_t_world)")
    cams = []
    for c, cand in enumerate(candidates):
        if isinstance(cand, View):
            cand = (cand.K, cand.cam_R_world, cand.cam_t_world)
        if not isinstance(cand, Sequence) or len(cand) != 3:
            raise ValueError(f"candidates[{c}]: expected a triple (K, cam_R_world, cam_t_world) or a View")
        cams.append(_candidate(*cand, f"candidates[{c}]."))
    approx = parse_approximation(approx)
    draws = _draws(fused, samples, generator).to(kp.dtype)
    return torch.stack([_gain(fused, kp, draws, t, K, R, tc, sigma_px, size, approx, interpolation,
                              f"candidates[{c}].") for c, (K, R, tc) in enumerate(cams)])


def choose_next_view(fused, keypoints, candidates, world_t, sigma_px: float | ViewpointWidths = 1.0,
                     size: int = 64, samples: int = 64, approx: Approximation = COUPLED, *,
                     interpolation="bilinear", generator: torch.Generator | None = None) -> int:
    """The index of the candidate camera of largest :func:`information_gains` (the next best view).

    Args:
        as for :func:`information_gains`.

    Returns:
        An index into ``candidates``.
    """
    gains = information_gains(fused, keypoints, candidates, world_t, sigma_px, size, samples, approx,
                              interpolation=interpolation, generator=generator)
    return int(torch.argmax(gains))
