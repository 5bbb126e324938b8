"""kipode: Ki-Pode, keypoint-based implicit pose distribution estimation of rigid objects.

A small library behind step-by-step notebooks. The modules, in the order data flows
through them (see DESIGN.md): ``so3``, ``camera``, ``likelihood``, ``distribution``, ``objects``,
``keypoints``, ``rendering``, ``data``, ``model``, ``checkpoint``, ``config``, ``train``, ``recipes``
(training recipes), ``distributed`` (kipode under torchrun), ``oracle``,
``cases``, ``evaluate``, ``compare``, ``calibration``, ``viz``, ``widgets``, ``cli``, and ``toy`` (the
exactly solvable toy world of the first lessons), ``paper`` (the paper's figures) and ``seeds`` (the roles of
the synthetic test seeds). Equation numbers refer to Iversen, Haugaard and
Buch, BMVC 2022.

What the notebooks use most is re-exported here, imported on first use; so is every submodule
(``kipode.so3``, ...), so ``import kipode`` itself loads nothing heavy (no torch, no healpy).
"""

import importlib

# What ``import kipode`` offers, and the module each name lives in. The modules are imported on first
# use (PEP 562), so ``import kipode`` stays cheap: a worker process that only renders images never loads
# healpy, roma or torch.compile's machinery. The renderer's module is ``kipode.rendering``, so that
# ``kipode.render`` is always the function (a submodule of that name would shadow it once imported).
_EXPORTS = {
    "ShapeError": "kipode._checks",
    "quick_mode": "kipode._env",
    "crop_intrinsics": "kipode.camera", "crop_matrix": "kipode.camera", "project": "kipode.camera",
    "transform_points": "kipode.camera",
    "load_model": "kipode.checkpoint",
    "RotationDistribution": "kipode.distribution", "refined_rotation_distribution": "kipode.distribution",
    "rotation_distribution": "kipode.distribution",
    "farthest_point_sampling": "kipode.keypoints",
    "per_keypoint_log_likelihood": "kipode.likelihood", "pose_log_likelihood": "kipode.likelihood",
    "KeypointUNet": "kipode.model", "predict_log_heatmaps": "kipode.model",
    "OBJECT_NAMES": "kipode.objects", "default_objects": "kipode.objects", "make_object": "kipode.objects",
    "geodesic_distance": "kipode.so3", "healpix_grid": "kipode.so3", "nearest": "kipode.so3",
    "random_rotations": "kipode.so3",
    "render": "kipode.rendering", "render_scene": "kipode.rendering",
}
_SUBMODULES = ("so3", "camera", "likelihood", "distribution", "objects", "keypoints", "rendering", "data",
               "model", "checkpoint", "config", "train", "recipes", "distributed", "oracle", "cases",
               "evaluate", "compare", "calibration", "viz", "widgets", "cli", "toy", "paper", "seeds")


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"kipode.{name}")
    else:
        raise AttributeError(f"module 'kipode' has no attribute {name!r}")
    globals()[name] = value  # the next access is a plain lookup
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS) | set(_SUBMODULES))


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
