"""kipode: Ki-Pode, keypoint-based implicit pose distribution estimation of rigid objects.

A small library behind step-by-step notebooks. The modules, in the order data flows
through them (see DESIGN.md): ``so3``, ``camera``, ``likelihood``, ``distribution``,
``objects``, ``keypoints``, ``render``, ``data``, ``model``, ``train``, ``evaluate``,
``viz``, ``widgets``. Equation numbers refer to Iversen, Haugaard and Buch, BMVC 2022.
"""

from kipode._checks import ShapeError
from kipode._env import quick_mode
from kipode.camera import crop_intrinsics, crop_matrix, project, transform_points

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "ShapeError",
    "quick_mode",
    "project",
    "transform_points",
    "crop_matrix",
    "crop_intrinsics",
]
