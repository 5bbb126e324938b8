"""``python -m kipode render``: write a synthetic BOP dataset
(:func:`kipode.data.render_config.render_dataset`).

Of kipode's procedural objects by default, or of anyone's objects with ``--models DIR`` (a BOP
``models/`` folder: meshes in millimetres, ``models_info.json``), e.g. training data for LM-O:
``python -m kipode render --models ../shared/bop/lmo/models --camera ../shared/bop/lmo/camera.json
--distance 346 1500 --out runs/lmo_synth --images 6000``.
"""

from __future__ import annotations

import argparse

from kipode._configs import add_arguments, from_args
from kipode.data.render_config import RenderConfig, render_dataset
from kipode.data.synthetic import default_render_workers
from kipode.objects import OBJECT_NAMES

__all__ = ["add_parser", "run"]

#: Help the command line adds to a field's doc (what only the terminal needs to know).
_EXTRA_HELP = {
    "objects": f"objects to show: names or obj_ids (procedural: {', '.join(OBJECT_NAMES)}; default: all)",
    "workers": "processes rendering in parallel (default: the CPU count, at most 8: "
               f"{default_render_workers()})",
}


def add_parser(sub) -> None:
    p = sub.add_parser("render", help="write a synthetic BOP dataset (procedural objects, or --models)",
                       description="Render images of kipode's procedural objects, or of a BOP models "
                                   "folder's objects (--models), with BOP annotations (scene_gt, "
                                   "scene_camera, "
                                   "scene_gt_info, masks, models) into OUT/SPLIT: random backgrounds, "
                                   "lighting and occluders. Resumable: run it again to finish an "
                                   "interrupted split or to add images (a larger --images).")
    add_arguments(p, RenderConfig)  # one option per field, its help the field's doc
    for action in p._actions:
        if action.dest in _EXTRA_HELP:
            action.help = _EXTRA_HELP[action.dest]


def run(args: argparse.Namespace) -> int:
    config = from_args(RenderConfig, args)
    info = render_dataset(config)
    if not config.progress:  # with the bar, write_dataset prints this summary itself
        print(f"{info['root']}/{info['split']}: {info['n_images']} images ({info['n_written']} new), "
              f"{info['n_instances']} object instances, {info['bytes'] / 1e6:.1f} MB")
    return 0
