"""kipode: Ki-Pode, keypoint-based implicit pose distribution estimation of rigid objects.

A small library behind step-by-step notebooks. The modules, in the order data flows
through them (see DESIGN.md): ``so3``, ``camera``, ``likelihood``, ``distribution``,
``objects``, ``keypoints``, ``render``, ``data``, ``model``, ``checkpoint``, ``train``,
``evaluate``, ``calibration``, ``viz``, ``widgets``, and ``toy`` (the exactly solvable toy
world of the first lessons). Equation numbers refer to Iversen, Haugaard and Buch, BMVC 2022.

What the notebooks use most is re-exported here; the picture modules (``kipode.viz``,
``kipode.widgets``) are imported on their own, so ``import kipode`` does not load ipywidgets.
"""

from kipode._checks import ShapeError
from kipode._env import quick_mode
from kipode.camera import crop_intrinsics, crop_matrix, project, transform_points
from kipode.checkpoint import load_model
from kipode.distribution import RotationDistribution, refined_rotation_distribution, rotation_distribution
from kipode.keypoints import farthest_point_sampling
from kipode.likelihood import per_keypoint_log_likelihood, pose_log_likelihood
from kipode.model import KeypointUNet, predict_log_heatmaps
from kipode.objects import OBJECT_NAMES, default_objects, make_object
from kipode.render import render, render_scene
from kipode.so3 import geodesic_distance, healpix_grid, nearest, random_rotations

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "ShapeError",
    "quick_mode",
    # geometry
    "project",
    "transform_points",
    "crop_matrix",
    "crop_intrinsics",
    "healpix_grid",
    "nearest",
    "geodesic_distance",
    "random_rotations",
    # the engine
    "pose_log_likelihood",
    "per_keypoint_log_likelihood",
    "rotation_distribution",
    "refined_rotation_distribution",
    "RotationDistribution",
    # data
    "OBJECT_NAMES",
    "make_object",
    "default_objects",
    "farthest_point_sampling",
    "render",
    "render_scene",
    # the network
    "KeypointUNet",
    "predict_log_heatmaps",
    "load_model",
]
