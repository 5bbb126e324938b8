"""The evaluation pipeline: :class:`EvalConfig` and :func:`run_evaluation`, one path from options to numbers.

The paper's protocol on a model or an oracle (:mod:`kipode.evaluate`), as ``python -m kipode evaluate``
runs it: the command line builds an :class:`EvalConfig` from its options (one per field,
:mod:`kipode._configs`) and calls :func:`run_evaluation`; a script or a notebook builds the config
directly.

Several approximations (``approx=["coupled", "independent", "8", "calibrated", "robust"]``) re-score
the same heatmaps side by side (:func:`kipode.compare.compare_approximations`); the first one's numbers
are the single-approximation fields. ``calibrated`` fits tau on validation crops: the next
``calibration_images`` instances of each object in the same split, after the test ones.
``oracle_pose_noise=DEG`` draws the pose-uncertain oracle's heatmaps (:mod:`kipode.oracle`; true
position known), whose exact rotation distribution is then the reference (KL to it). ``views=K``
(K > 1) scores the same object instances of a multi-view set with 1, 2, ..., K views fused
(:mod:`kipode.multiview_eval`): a synthetic one made from ``seed``
(:func:`kipode.data.multiview_data.synthetic_multiview_test_set`) or a BOP dataset whose cameras
``scene_camera.json`` holds (``cameras="dataset"``) or its static objects' ground truth gives
(``cameras="objects"``, LM-O); the results add ``"views"`` and ``"by_views"``.

Errors name the options by their command-line spelling (``--oracle``), the field of the same name.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from kipode import distributed
from kipode._io import display_path
from kipode.cases import select_items
from kipode.checkpoint import check_objects_match, keypoints_from_meta
from kipode.compare import CALIBRATED, ApproximationComparison, compare_approximations, named_approximations
from kipode.data.bop import BopDataset, dataset_objects
from kipode.data.crops import CropDataset
from kipode.data.multiview_data import CAMERA_SOURCES, scene_cameras, synthetic_multiview_test_set
from kipode.data.testset import synthetic_test_set
from kipode.evaluate import make_cases
from kipode.keypoints import object_keypoints
from kipode.methods import load_method
from kipode.metrics import paired_mean_ll
from kipode.multiview_eval import evaluate_views, make_view_groups
from kipode.oracle import MAX_POSE_NOISE_DEG, pose_uncertain_oracle, symmetry_mixtures
from kipode.seeds import seed_role, seed_served
from kipode.so3 import check_recursion

__all__ = ["EvalConfig", "run_evaluation"]


@dataclass
class EvalConfig:
    """The settings of one evaluation (the options of ``python -m kipode evaluate``).

    Attributes:
        checkpoint: model checkpoint (default: the shipped model, data/models/default.pt)
        oracle: use Gaussian heatmaps of this width (pixels) around the true keypoints instead of a
            model: an ideal-network reference and a smoke test
        oracle_symmetric: with --oracle: mix each keypoint's Gaussian over the object's symmetries (the
            clamp's half turn, the bowl's turns about its axis): a perfect network that cannot tell the
            symmetric poses apart
        dataset: 'synthetic' (a fresh test set made from --seed, cached in the user's cache folder) or
            the root of a BOP dataset
        split: BOP split to read
        seed: seed of the test set, the crops and the position noise
        images_per_object: test images per object
        recursion: HEALPix recursion of the rotation grid, coarse-to-fine above 3
        approx: one or more approximations, scored side by side on the same heatmaps: 'coupled' (Eq.
            6), 'independent' (Eq. 4), a number tau, 'robust' (heatmaps mixed with a uniform outlier
            density) or 'calibrated' (tau fitted on validation crops); the first gives the
            single-approximation numbers (default: coupled)
        oracle_pose_noise: the pose-uncertain oracle: heatmaps that are the exact keypoint marginals of
            a Gaussian rotation law of DEG degrees around a centre drawn near the truth, at the true
            position; its exact distribution is the reference (KL to it). With --oracle, SIGMA_PX is
            the heatmaps' blur (default 0.5 px)
        calibration_images: with --approx calibrated: validation instances per object to fit tau on,
            taken after the test ones in the same split (default: --images-per-object)
        translation_steps: translation grid points per image axis over 10 mm (the paper's 11 x 11)
        json: write the results as JSON here
        crops: with --json: also write every crop's log-likelihood, credible mass and spread
        views: fuse up to K views of each object instance of a multi-view set and score the same
            instances with 1, 2, ..., K views (JSON: 'views', 'by_views'); with --dataset synthetic a
            multi-view test set of --images-per-object instances per object seen by K cameras (1: the
            single-view protocol)
        cameras: with --views K > 1: where the cameras' poses come from: 'dataset'
            (scene_camera.json's cam_R_w2c / cam_t_w2c) or 'objects' (a static scene's ground truth,
            the consensus of its objects: LM-O) (default: dataset)
        progress: show the progress bars
    """

    checkpoint: str | None = None
    oracle: float | None = field(default=None, metadata={"metavar": "SIGMA_PX"})
    oracle_symmetric: bool = field(default=False, metadata={"action": "store_true"})
    dataset: str = "synthetic"
    split: str = "test"
    seed: int = 0
    images_per_object: int = 20
    recursion: int = 3
    approx: list[str] = field(default_factory=lambda: ["coupled"],
                              metadata={"nargs": "+", "metavar": "APPROX"})
    oracle_pose_noise: float | None = field(default=None, metadata={"metavar": "DEG"})
    calibration_images: int | None = field(default=None, metadata={"metavar": "N"})
    translation_steps: int = 11
    json: str | None = field(default=None, metadata={"metavar": "OUT"})
    crops: bool = field(default=False, metadata={"action": "store_true"})
    views: int = field(default=1, metadata={"metavar": "K"})
    cameras: str | None = field(default=None, metadata={"choices": CAMERA_SOURCES})
    progress: bool = field(default=True, metadata={"flag": "--no-progress", "action": "store_false",
                                                   "help": "hide the progress bars"})


def _crop_dataset(records, keypoints, crop_size: int, seed: int):
    return CropDataset(records, keypoints, crop_size=crop_size, augment=False, seed=seed,
                       position_noise=0.010)


def _split_per_object(cases, n_test: int):
    """The first ``n_test`` cases of each object, and the rest (the order within an object kept)."""
    counts: dict[str, int] = {}
    test, rest = [], []
    for c in cases:
        counts[c.name] = counts.get(c.name, 0) + 1
        (test if counts[c.name] <= n_test else rest).append(c)
    return test, rest


def _seed_role(config: EvalConfig) -> str | None:
    """The synthetic test seed's role (data/seeds.toml), warned about on the terminal when it is not
    "test"; ``None`` for a dataset on disk."""
    if config.dataset != "synthetic":
        return None
    role = seed_role(config.seed)
    if role != "test":
        print(f"warning: seed {config.seed} has the role {role!r} in data/seeds.toml "
              f"({seed_served(config.seed)}); numbers on it are not an honest test estimate: use a test seed",
              file=sys.stderr)
    return role


def _finish(js: dict, config: EvalConfig) -> dict:
    """The results with the synthetic seed's role added, written to ``config.json`` when it is set."""
    if config.dataset == "synthetic":
        js = {**js, "seed": int(config.seed), "seed_role": seed_role(config.seed)}
    if config.json:
        out = Path(config.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(js, indent=2) + "\n")
        print(f"wrote {out}")
    return js


def _run_own_density(config: EvalConfig, method, dataset, objects, root: Path, *,
                     t_data: float) -> dict:
    """The protocol for a method whose network gives the density itself (IPDF): the same crops
    (cut around the same keypoints as Ki-Pode's), grid and metric; no approximation applies."""
    if list(config.approx) != ["coupled"] or config.calibration_images is not None:
        raise ValueError(f"--approx, --calibration-images: {config.checkpoint} is a {method.name} network, "
                         "whose density is its own; approximations of the keypoint likelihood apply to "
                         "Ki-Pode models only")
    # The crop boxes are drawn around the projected keypoints and the silhouette: the keypoints
    # Ki-Pode's models use (furthest points, N = 16, seed 0), so both methods see the same crops.
    crops = _crop_dataset(list(dataset), object_keypoints(objects), method.card.crop_size, config.seed)
    items, _ = select_items(crops, config.images_per_object)
    t1 = time.perf_counter()
    items = list(items)
    t_crops = time.perf_counter() - t1
    result, _ = method.evaluate(items, recursion=config.recursion, names={o.obj_id: o.name for o in objects},
                                symmetries={o.obj_id: o.symmetries() for o in objects}, seed=config.seed,
                                progress=config.progress)
    n = sum(o.n for o in result.objects.values())
    print(f"kipode evaluate: {method.name} model {config.checkpoint} on {display_path(root)} "
          f"({config.split}), seed {config.seed}")
    print(result.table())
    print(f"time: data {t_data:.1f} s, crops {t_crops:.1f} s, network + distributions {result.seconds:.1f} s "
          f"({1000 * result.seconds / n:.0f} ms per image)")
    # One process made these numbers (under torchrun, rank 0 alone evaluates such a model).
    js = dict(result.to_json(crops=config.crops), processes=1,
              seconds={"data": t_data, "crops": t_crops, "distributions": result.seconds})
    return _finish(js, config)


def _pose_noise_blur(config: EvalConfig) -> float:
    """The pose-uncertain oracle's blur in px: ``--oracle SIGMA`` when given, else 0.5."""
    return config.oracle if config.oracle is not None else 0.5


def _bop_root(config: EvalConfig) -> Path:
    """``config.dataset`` as a BOP dataset's root folder (an error naming it when it is not a folder)."""
    root = Path(config.dataset)
    if not root.is_dir():
        raise FileNotFoundError(f"--dataset: {root} is not a folder (give 'synthetic' or a BOP root)")
    return root


def _read_dataset(root: Path, split: str):
    """``(dataset, objects, names)``: the split's records, the dataset's own objects (never another
    dataset's) and ``{obj_id: name}``."""
    dataset = BopDataset(root, split=split)
    if not len(dataset):
        raise ValueError(f"--dataset: {root} ({split}) has no usable records")
    objects = dataset_objects(root, obj_ids=dataset.obj_ids)
    return dataset, objects, {o.obj_id: o.name for o in objects}


def _heatmap_source(config: EvalConfig, objects, names: dict[int, str]):
    """Where the heatmaps come from: ``(method or None, keypoints, crop_size, description)``.

    The oracles (``--oracle``, ``--oracle-pose-noise``) need no network: ``method`` is None, the
    keypoints are the dataset's objects' own and the crops 64 px. Otherwise the checkpoint's method,
    its keypoints and crop size, after checking that it knows the dataset's objects.
    """
    deg = config.oracle_pose_noise
    if config.oracle is not None or deg is not None:
        if deg is not None:
            blur = _pose_noise_blur(config)
            source = (f"pose-uncertain oracle heatmaps ({deg:g} degrees, blur {blur:g} px, "
                      "true position; "
                      "the exact distribution is the reference)")
        else:
            kind = "symmetric oracle" if config.oracle_symmetric else "oracle"
            source = f"{kind} heatmaps (sigma {config.oracle:g} px)"
        return None, object_keypoints(objects), 64, source
    method = load_method(config.checkpoint)
    check_objects_match(method.meta, names, where=config.checkpoint or "the shipped model")
    keypoints = keypoints_from_meta(method.meta) if method.uses_approximations else None
    return (method, keypoints, int(method.meta.get("crop_size", 64)),
            f"model {config.checkpoint or 'shipped default'}")


def _run_views(config: EvalConfig) -> dict:
    """``--views K`` (K > 1): the same instances scored with 1 .. K views fused
    (:mod:`kipode.multiview_eval`)."""
    K = int(config.views)
    named = named_approximations(config.approx)
    if CALIBRATED in named.values():
        raise ValueError("--approx calibrated: not with --views > 1; fit tau with --views 1 (its JSON's "
                         "calibration.tau_mean_ll) and give it as a number, --approx TAU")
    if config.calibration_images is not None:
        raise ValueError("--calibration-images: only with --approx calibrated and --views 1")
    if config.oracle_pose_noise is not None:
        raise ValueError("--oracle-pose-noise: not with --views > 1 (its laws are drawn per crop, not "
                         "one per object in the world)")
    progress = config.progress
    ctx = distributed.setup("cpu")
    if ctx.world > 1:
        raise ValueError("--views: the multi-view evaluation runs in one process; run it without torchrun")
    cameras = config.cameras or "dataset"
    t0 = time.perf_counter()
    if config.dataset == "synthetic":
        _seed_role(config)
        if cameras != "dataset":
            raise ValueError("--cameras objects: for a BOP --dataset; the synthetic multi-view set records "
                             "its cameras (--cameras dataset)")
        root = synthetic_multiview_test_set(config.seed, config.images_per_object, K, progress=progress)
    else:
        root = _bop_root(config)
    dataset, objects, names = _read_dataset(root, config.split)
    method, keypoints, crop_size, source = _heatmap_source(config, objects, names)
    if method is not None and not method.uses_approximations:
        raise ValueError(f"--views: {config.checkpoint} is a {method.name} network, whose density is its "
                         "own; views are fused through Ki-Pode's keypoint likelihoods (a Ki-Pode model "
                         "or --oracle)")
    model = method.network if method is not None else None
    try:
        cams = scene_cameras(dataset, cameras)
    except ValueError as err:
        raise ValueError(f"--cameras {cameras}: {err}") from err
    t_data = time.perf_counter() - t0
    t1 = time.perf_counter()
    groups = make_view_groups(dataset, keypoints, views=K, cameras=cams, model=model,
                              oracle_sigma=config.oracle if config.oracle is not None else 1.0,
                              oracle_symmetries=(symmetry_mixtures(objects) if config.oracle_symmetric
                                                 else None),
                              names=names, symmetries={o.obj_id: o.symmetries() for o in objects},
                              crop_size=crop_size, seed=config.seed,
                              groups_per_object=config.images_per_object,
                              progress=progress)
    t_heat = time.perf_counter() - t1
    evaluations = {name: evaluate_views(groups, K, recursion=config.recursion, approx=spec, seed=config.seed,
                                        translation_steps=config.translation_steps, progress=progress)
                   for name, spec in named.items()}
    first = evaluations[next(iter(named))]
    print(f"kipode evaluate: {source} on {display_path(root)} ({config.split}), seed {config.seed}, "
          f"1 .. {K} views fused ({cameras} cameras)")
    print(first.results[K].table())
    for name, ev in evaluations.items():
        print(f"\n{name}: " + ev.table())
    secs = sum(ev.seconds for ev in evaluations.values())
    print(f"time: data {t_data:.1f} s, crops + heatmaps {t_heat:.1f} s, distributions {secs:.1f} s "
          f"({len(groups)} instances x {K} view counts, {len(named)} approximation(s))")
    js = first.results[K].to_json(crops=config.crops)
    js.update(first.to_json(crops=config.crops))
    js["approximations"] = {name: {**ev.results[K].to_json(), **ev.to_json()}
                            for name, ev in evaluations.items()}
    if len(evaluations) > 1:
        js["paired"] = paired_mean_ll({name: ev.results[K] for name, ev in evaluations.items()})
    js["cameras"] = cameras
    js["seconds"] = {"data": t_data, "crops_and_heatmaps": t_heat, "distributions": secs}
    js["processes"] = 1
    return _finish(js, config)


def run_evaluation(config: EvalConfig) -> dict | None:
    """Run the protocol ``config`` describes, print its tables and return its results.

    The one path from a set of options to the numbers: the command line (``python -m kipode
    evaluate``), scripts and notebooks call it alike. Prints the per-object table (and the
    approximations side by side, the calibration, the timings) as the command does.

    Args:
        config: the evaluation's settings.

    Returns:
        The results as the command's ``--json`` writes them (``mean_ll``, ``mean_ll_ci``, ``objects``,
        ``approximations``, ``paired``, ``seed_role``, ...; also written to ``config.json`` when set),
        or ``None`` in a torchrun process other than rank 0.

    Example:
        >>> js = run_evaluation(EvalConfig(oracle=1.0, images_per_object=1, recursion=0,
        ...                                translation_steps=1, progress=False))  # doctest: +SKIP
    """
    progress = config.progress
    approximations = list(named_approximations(config.approx).values())  # checked before any work
    check_recursion(config.recursion)
    if config.images_per_object < 1:
        raise ValueError(f"--images-per-object: must be positive, got {config.images_per_object}")
    deg = config.oracle_pose_noise
    if config.oracle is not None and config.checkpoint is not None:
        raise ValueError("--oracle, --checkpoint: give one of them (the oracle needs no model)")
    if deg is not None and config.checkpoint is not None:
        raise ValueError("--oracle-pose-noise, --checkpoint: give one of them (the oracle needs no model)")
    if config.oracle_symmetric and config.oracle is None:
        raise ValueError("--oracle-symmetric: needs --oracle SIGMA_PX (it shapes the oracle's heatmaps)")
    if config.oracle_symmetric and deg is not None:
        raise ValueError("--oracle-symmetric, --oracle-pose-noise: give one of them")
    if deg is not None and not 0 < deg <= MAX_POSE_NOISE_DEG:
        raise ValueError(f"--oracle-pose-noise: the law's width must be in (0, {MAX_POSE_NOISE_DEG:g}] "
                         f"degrees, got {deg}")
    if config.oracle is not None and not config.oracle > 0:
        raise ValueError(f"--oracle: the Gaussians' width must be a positive number of pixels, "
                         f"got {config.oracle}")
    if isinstance(config.views, bool) or not isinstance(config.views, int) or config.views < 1:
        raise ValueError(f"--views: must be a positive int (1: the single-view protocol), "
                         f"got {config.views!r}")
    if config.views > 1:
        return _run_views(config)
    if config.cameras is not None:
        raise ValueError("--cameras: only with --views K > 1 (the cameras of a multi-view set)")
    n_cal = 0
    if CALIBRATED in approximations:
        n_cal = config.images_per_object if config.calibration_images is None else config.calibration_images
        if n_cal < 1:
            raise ValueError(f"--calibration-images: must be positive, got {n_cal}")
    elif config.calibration_images is not None:
        raise ValueError("--calibration-images: only with --approx calibrated")
    t0 = time.perf_counter()
    ctx = distributed.setup("cpu")  # under torchrun: each process scores its block of the cases
    progress = progress and ctx.main  # one set of progress bars
    if config.dataset == "synthetic":
        if ctx.main:
            _seed_role(config)
        with distributed.main_first():  # rank 0 renders the test set, the others then read it
            root = synthetic_test_set(config.seed, config.images_per_object + n_cal, progress=progress)
    else:
        root = _bop_root(config)
    dataset, objects, names = _read_dataset(root, config.split)
    method, keypoints, crop_size, source = _heatmap_source(config, objects, names)
    if method is not None and not method.uses_approximations:  # its own density (IPDF); rank 0 does it all
        return _run_own_density(config, method, dataset, objects, root, t_data=time.perf_counter() - t0) \
            if ctx.main else None
    model = method.network if method is not None else None
    t_data = time.perf_counter() - t0
    # Crop i is drawn from (seed, i) over the whole split, so an image's crop does not depend on
    # how many images are asked for; make_cases cuts only the first crops of each object.
    crops = _crop_dataset(list(dataset), keypoints, crop_size, config.seed)
    t1 = time.perf_counter()
    cases = make_cases(crops, keypoints, model=model, images_per_object=config.images_per_object + n_cal,
                       oracle_sigma=config.oracle if config.oracle is not None else 1.0,
                       oracle_symmetries=symmetry_mixtures(objects) if config.oracle_symmetric else None,
                       names=names, symmetries={o.obj_id: o.symmetries() for o in objects},
                       progress=progress)
    laws = None
    if deg is not None:  # the oracle's heatmaps replace the plain ones (validation crops included)
        # A margin of half a crop on every side: a heatmap holds the exact marginal only within its
        # crop, and a turned object's keypoints leave a crop cut 20 % larger than the object.
        cases, laws = pose_uncertain_oracle(cases, deg, blur=_pose_noise_blur(config), seed=config.seed,
                                            margin=crop_size // 2)
    order = {id(c): i for i, c in enumerate(cases)}
    cases, val_cases = _split_per_object(cases, config.images_per_object)
    if laws is not None:
        laws = [laws[order[id(c)]] for c in cases]
    if n_cal and not val_cases:
        raise ValueError(f"--approx calibrated: {root} ({config.split}) has no instances beyond the "
                         f"{config.images_per_object} test ones per object to fit tau on; lower "
                         "--images-per-object")
    t_heat = time.perf_counter() - t1
    comparison = compare_approximations(cases, approximations, recursion=config.recursion, exact=laws,
                                        calibration_cases=val_cases if n_cal else None, seed=config.seed,
                                        translation_steps=config.translation_steps, progress=progress,
                                        shard=(ctx.rank, ctx.world) if ctx.world > 1 else None)
    parts = distributed.gather(comparison)  # rank 0 joins the blocks in order: one process's numbers
    if not ctx.main:
        return None
    comparison = ApproximationComparison.merged(parts) if ctx.world > 1 else comparison
    first = comparison.names[0]
    result = comparison.results[first]
    print(f"kipode evaluate: {source} on {display_path(root)} ({config.split}), seed {config.seed}")
    print(result.table())
    if len(comparison.names) > 1 or laws is not None:
        print(f"\napproximations side by side ({len(cases)} test crops):")
        print(comparison.table())
    if n_cal:
        fit = comparison.calibration
        print(f"calibration crops: {len(val_cases)}, the instances after the first "
              f"{config.images_per_object} "
              f"of each object in {config.split} (at most {n_cal} each), disjoint from the {len(cases)} test "
              f"crops; tau {fit.tau_mean_ll:.3g} (meanLL-optimal, used), {fit.tau_coverage:.3g} "
              "(coverage-matching)")
    secs = comparison.seconds
    print(f"time: data {t_data:.1f} s, crops + heatmaps {t_heat:.1f} s, distributions {secs:.1f} s "
          f"({1000 * secs / len(cases):.0f} ms per image, {len(comparison.names)} approximation(s)"
          f"{' and the calibration fit' if n_cal else ''})")
    # per approximation only when there are several (the top level holds the first one's)
    full = comparison.to_json(crops=config.crops and len(comparison.names) > 1)
    js = result.to_json(crops=config.crops)
    js["approximations"] = full["approximations"]
    if len(comparison.names) > 1:
        js["paired"] = full["paired"]
    if laws is not None:
        js["exact"] = full["exact"]
    if n_cal:
        js["calibration"] = {**full["calibration"], "validation_crops": len(val_cases)}
    js["seconds"] = {"data": t_data, "crops_and_heatmaps": t_heat, "distributions": secs}
    js["processes"] = ctx.world
    return _finish(js, config)
