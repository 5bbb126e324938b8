"""Where a camera sees an object from, and how wide a network's heatmaps are from there.

The next best view (:mod:`kipode.multiview`) predicts a candidate camera's heatmaps from the belief;
how sure the network would be depends on the side of the object the candidate sees (a keypoint behind
the object's own bulk gets a wide, guessed heatmap). :func:`viewing_directions` is that side, a unit
vector in the object's frame; :class:`ViewpointWidths` is a heatmap width per keypoint as a smooth
function of it, fitted on views of known pose (:func:`kipode.multiview_lab.fit_viewpoint_widths`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from kipode._checks import as_tensor, check_finite, check_shape

__all__ = ["viewing_directions", "ViewpointWidths"]


def viewing_directions(cam_R_obj, cam_t_obj) -> torch.Tensor:
    """Where a camera looks at an object from, in the object's frame: ``-cam_R_obj^T cam_t_obj``, unit.

    The camera's centre is ``x_obj = -R^T t`` in the object's frame; its direction is the side of the
    object the camera sees (pointing from the object's origin towards the camera).

    Args:
        cam_R_obj: ``(*, 3, 3)`` rotations.
        cam_t_obj: ``(*, 3)`` translations, metres (not zero: the camera is not at the object's origin).

    Returns:
        ``(*, 3)`` unit vectors, in the dtype of the inputs.

    Example:
        >>> viewing_directions(torch.eye(3), torch.tensor([0.0, 0.0, 0.5])).tolist()
        [-0.0, -0.0, -1.0]
    """
    R = as_tensor(cam_R_obj, "cam_R_obj")
    t = as_tensor(cam_t_obj, "cam_t_obj")
    check_shape(R, ("*", 3, 3), "cam_R_obj")
    check_shape(t, ("*", 3), "cam_t_obj")
    centre = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # (*, 3): the camera in the object's frame
    norm = centre.norm(dim=-1, keepdim=True)
    if not bool((norm > 0).all()):
        raise ValueError("cam_t_obj: a camera at the object's origin has no viewing direction")
    return centre / norm


@dataclass(frozen=True)
class ViewpointWidths:
    """A heatmap model for the next best view whose width depends on the keypoint and the viewpoint.

    From ``J`` views of known pose, each keypoint's heatmap width ``w_jn`` (pixels) and the direction
    ``d_j`` the view looked from (:func:`viewing_directions`, the object's frame). A candidate looking
    from ``d`` gets, for keypoint ``n``, ``exp(sum_j a_j(d) ln w_jn)`` with ``a_j = softmax_j(kappa d .
    d_j)``: a von Mises-Fisher weighted mean of the nearby views' log-widths (of their entropies, for
    entropy widths: ``ln w`` is affine in a Gaussian's entropy). ``kappa`` sets how near: weights
    fall to ``1/e`` about ``acos(1 - 1/kappa)`` away (41 degrees for 4).

    Attributes:
        directions: ``(J, 3)`` unit vectors, the object's frame (normalised on construction).
        widths: ``(J, N)`` pixels, > 0.
        kappa: the kernel's concentration, > 0.

    Example:
        >>> up_down = torch.tensor([[0.0, 0, 1], [0, 0, -1]])
        >>> m = ViewpointWidths(up_down, torch.tensor([[1.0, 2], [4, 8]]), kappa=20.0)
        >>> [[round(x, 3) for x in row] for row in m(torch.tensor([[0.0, 0, 1], [1, 0, 0]])).tolist()]
        [[1.0, 2.0], [2.0, 4.0]]
    """

    directions: torch.Tensor
    widths: torch.Tensor
    kappa: float = 4.0

    def __post_init__(self):
        d = as_tensor(self.directions, "directions")
        w = as_tensor(self.widths, "widths")
        if not d.is_floating_point():
            d = d.to(torch.get_default_dtype())
        check_shape(d, (None, 3), "directions")
        check_shape(w, (d.shape[0], None), "widths")
        check_finite(d, "directions")
        if not w.is_floating_point() or not bool(torch.isfinite(w).all()) or not bool((w > 0).all()):
            raise ValueError("widths: must be finite positive pixels")
        norm = d.norm(dim=-1, keepdim=True)
        if not bool((norm > 0).all()):
            raise ValueError("directions: a zero vector has no direction")
        k = self.kappa
        if isinstance(k, bool) or not isinstance(k, (int, float)) or not k > 0 or k == float("inf"):
            raise ValueError(f"kappa: must be a finite positive number, got {k!r}")
        object.__setattr__(self, "directions", d / norm)
        object.__setattr__(self, "widths", w.to(d.dtype))

    @property
    def n_keypoints(self) -> int:
        """``N``."""
        return int(self.widths.shape[1])

    def __call__(self, directions) -> torch.Tensor:
        """The widths from ``directions`` ``(*, 3)`` (any length, the object's frame): ``(*, N)`` pixels."""
        d = as_tensor(directions, "directions")
        check_shape(d, ("*", 3), "directions")
        d = d.to(self.directions.dtype)
        d = d / d.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(d.dtype).tiny)
        a = torch.softmax(self.kappa * d @ self.directions.T, dim=-1)  # (*, J)
        return (a @ self.widths.log()).exp()  # (*, N)
