"""A reader of BOP datasets: kipode's synthetic ones or real YCB-V / T-LESS downloads.

:class:`BopDataset` is a sequence with one :class:`BopRecord` per annotated object instance
(scene, image, ground-truth index), sorted by scene, image and index. It reads the three
JSON files of every scene folder up front (checked: a malformed file, a missing key, a
non-rotation or millimetre/metre confusion raises an error naming the file and the image)
and loads images lazily. The paper's filter keeps an instance when it appears in the image
and is at most ``max_occlusion`` (95 %) occluded: ``px_count_visib > 0`` and
``visib_fract >= 1 - max_occlusion``.

Only ``rgb/`` (``.png`` or ``.jpg``) and the JSON files are required; ``depth/``, ``mask/``
and ``mask_visib/`` are read when present. Models: ``models/`` (or ``models_cad/``,
``models_eval/``, whichever exists first) with ``models_info.json``; each mesh is loaded on
first use into ``dataset.models[obj_id]`` (a ``trimesh.Trimesh`` in metres).

Example:
    >>> import tempfile
    >>> from kipode.objects import make_object
    >>> from kipode.data.synthetic import write_dataset
    >>> root = tempfile.mkdtemp()
    >>> _ = write_dataset(root, [make_object("mug")], n_images=3, width=160, height=120,
    ...                   K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], progress=False)
    >>> ds = BopDataset(root, split="train")
    >>> r = ds[0]
    >>> r.obj_id, r.rgb.shape, r.K.shape, r.R.shape, r.t.shape
    (5, (120, 160, 3), (3, 3), (3, 3), (3,))
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kipode.data.bop_io import parse_camera, parse_camera_pose, parse_pose, read_image, read_json
from kipode.objects import OBJECT_NAMES, ObjectModel, load_bop_objects, load_mesh, make_object

__all__ = ["BopRecord", "BopDataset", "dataset_objects", "find_models_dir", "lmo_root", "LMO_DOWNLOAD"]

_MODEL_DIRS = ("models", "models_cad", "models_eval", "models_fine", "models_reconst")


@dataclass(eq=False)
class BopRecord:
    """One annotated object instance of a BOP dataset.

    Attributes:
        scene_id, im_id, gt_idx: where it is (``gt_idx`` is its index in ``scene_gt.json``).
        obj_id: the object's BOP id.
        K: ``(3, 3)`` float64 intrinsics of the image.
        R: ``(3, 3)`` float64 rotation ``cam_R_m2c``.
        t: ``(3,)`` float64 translation ``cam_t_m2c`` in metres.
        bbox_obj, bbox_visib: ``(4,)`` int boxes ``[x, y, w, h]`` in pixels of the whole and of the
            visible silhouette (``[-1, -1, -1, -1]`` when empty).
        visib_fract: visible share of the silhouette, in [0, 1].
        px_count_visib: number of visible pixels.
        rgb_path: the image file; ``rgb`` loads it, ``(H, W, 3)`` uint8 RGB.
        depth_scale: mm per depth unit, or None.
        cam_R_w2c, cam_t_w2c: the camera's pose in the world, ``(3, 3)`` float64 and ``(3,)`` float64
            metres (``x_cam = cam_R_w2c @ x_world + cam_t_w2c``), where ``scene_camera.json`` holds
            BOP's ``cam_R_w2c`` / ``cam_t_w2c`` (kipode's multi-view sets,
            :mod:`kipode.data.multiview_data`); else None.
    """

    scene_id: int
    im_id: int
    gt_idx: int
    obj_id: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    visib_fract: float
    px_count_visib: int
    rgb_path: Path
    depth_scale: float | None = None
    cam_R_w2c: np.ndarray | None = None
    cam_t_w2c: np.ndarray | None = None

    @property
    def rgb(self) -> np.ndarray:
        """The image, ``(H, W, 3)`` uint8 RGB (a grey image is repeated to 3 channels)."""
        img = read_image(self.rgb_path)
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=2)
        return img

    @property
    def scene_dir(self) -> Path:
        return self.rgb_path.parent.parent

    @property
    def depth(self) -> np.ndarray | None:
        """Depth in metres ``(H, W)`` float32 (0 where unknown), or None when there is no depth file."""
        path = self.scene_dir / "depth" / f"{self.im_id:06d}.png"
        if not path.exists():
            return None
        if self.depth_scale is None:
            raise ValueError(f"{self.scene_dir / 'scene_camera.json'}: image {self.im_id} has a depth file "
                             "but no 'depth_scale'")
        import cv2

        d = read_image(path, flags=cv2.IMREAD_UNCHANGED)
        return (d.astype(np.float32) * (self.depth_scale / 1000.0)).astype(np.float32)

    def _mask(self, sub: str) -> np.ndarray | None:
        import cv2

        path = self.scene_dir / sub / f"{self.im_id:06d}_{self.gt_idx:06d}.png"
        return read_image(path, flags=cv2.IMREAD_GRAYSCALE) > 127 if path.exists() else None

    @property
    def mask(self) -> np.ndarray | None:
        """The full silhouette ``(H, W)`` bool from ``mask/``, or None when absent."""
        return self._mask("mask")

    @property
    def mask_visib(self) -> np.ndarray | None:
        """The visible silhouette ``(H, W)`` bool from ``mask_visib/``, or None when absent."""
        return self._mask("mask_visib")


class _Models(Mapping):
    """obj_id -> trimesh (metres), loaded on first access from ``obj_{id:06d}.ply``."""

    def __init__(self, folder: Path | None, ids: Iterable[int]):
        self.folder = folder
        self.ids = sorted(ids)
        self._cache: dict = {}

    def path(self, obj_id: int) -> Path:
        if obj_id not in self.ids:
            raise KeyError(f"obj_id {obj_id} is not in models_info.json; available ids: {self.ids}")
        if self.folder is None:
            raise FileNotFoundError("the dataset has no models folder")
        return self.folder / f"obj_{obj_id:06d}.ply"

    def __getitem__(self, obj_id: int):
        if obj_id not in self._cache:
            self._cache[obj_id] = load_mesh(self.path(obj_id), units="mm")
        return self._cache[obj_id]

    def __iter__(self):
        return iter(self.ids)

    def __len__(self) -> int:
        return len(self.ids)


class BopDataset:
    """The annotated object instances of one split of a BOP dataset.

    Args:
        root: the dataset folder (holding ``models/`` and the split folder).
        split: the split folder's name, e.g. ``"test"``, ``"train"``, ``"train_pbr"``; a path
            relative to ``root`` also works.
        max_occlusion: keep instances with ``visib_fract >= 1 - max_occlusion`` that are seen
            at all (the paper: 0.95); ``None`` keeps every instance.
        obj_ids: keep only these objects (default: all).
        scene_ids: read only these scene folders (default: all).
        models_dir: the models folder under ``root`` (default: the first of ``models``,
            ``models_cad``, ``models_eval``, ... that exists).

    Attributes:
        records: the list of :class:`BopRecord`; ``len(ds)`` and ``ds[i]`` index it.
        models: mapping ``obj_id -> trimesh.Trimesh`` (metres), loaded lazily.
        models_info: mapping ``obj_id -> dict`` from ``models_info.json`` (millimetres).
        obj_ids: the object ids present in the records.
    """

    def __init__(self, root, split: str = "test", *, max_occlusion: float | None = 0.95, obj_ids=None,
                 scene_ids=None, models_dir: str | None = None):
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: dataset folder not found")
        split_dir = self.root / split
        if not split_dir.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir())
            raise FileNotFoundError(f"{split_dir}: split folder not found; {self.root} holds {have}")
        if max_occlusion is not None and not 0.0 <= float(max_occlusion) <= 1.0:
            raise ValueError(f"max_occlusion: must lie in [0, 1] or be None, got {max_occlusion!r}")
        self.max_occlusion = max_occlusion

        # Models and their info (optional for reading poses, required to check obj ids).
        if models_dir:
            folder = self.root / models_dir
            if not folder.is_dir():
                raise FileNotFoundError(f"{folder}: models folder not found")
        else:
            try:
                folder = find_models_dir(self.root)
            except FileNotFoundError:
                folder = None  # poses can be read without models; obj_ids are then not checked
        self.models_info: dict[int, dict] = {}
        if folder is not None and (folder / "models_info.json").exists():
            raw = read_json(folder / "models_info.json")
            if not isinstance(raw, dict):
                raise ValueError(f"{folder / 'models_info.json'}: expected a JSON object keyed by obj_id")
            for k, v in raw.items():
                if not str(k).isdigit() or not isinstance(v, dict) or "diameter" not in v:
                    raise ValueError(f"{folder / 'models_info.json'}: entry {k!r} must be an obj_id with "
                                     "a dict holding at least 'diameter' (mm)")
                self.models_info[int(k)] = v
        known = set(self.models_info) if self.models_info else None
        self.models = _Models(folder, self.models_info.keys())

        if obj_ids is not None:
            obj_ids = sorted(int(i) for i in obj_ids)
            if known is not None and not set(obj_ids) <= known:
                raise ValueError(f"obj_ids: {sorted(set(obj_ids) - known)} are not in the dataset's "
                                 f"models_info.json; available: {sorted(known)}")
        want_scenes = None if scene_ids is None else {int(s) for s in scene_ids}
        scenes = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if want_scenes is not None:
            scenes = [p for p in scenes if int(p.name) in want_scenes]
        if not scenes:
            raise FileNotFoundError(f"{split_dir}: holds no scene folders (named like 000000)")
        self.records: list[BopRecord] = []
        self.n_instances = 0
        for scene in scenes:
            self.records += self._read_scene(scene, known, obj_ids)
        self.obj_ids = sorted({r.obj_id for r in self.records})

    def _read_scene(self, scene: Path, known, obj_ids) -> list[BopRecord]:
        scene_id = int(scene.name)
        gt_all = read_json(scene / "scene_gt.json")
        cam_all = read_json(scene / "scene_camera.json")
        info_all = read_json(scene / "scene_gt_info.json")
        for name, d in (("scene_gt", gt_all), ("scene_camera", cam_all), ("scene_gt_info", info_all)):
            if not isinstance(d, dict):
                raise ValueError(f"{scene / (name + '.json')}: expected a JSON object keyed by image id")
        rgb_dir = scene / "rgb"
        if not rgb_dir.is_dir():
            gray = scene / "gray"
            if not gray.is_dir():
                raise FileNotFoundError(f"{rgb_dir}: image folder not found")
            rgb_dir = gray
        out = []
        for key in sorted(gt_all, key=lambda k: int(k) if str(k).isdigit() else -1):
            if not str(key).isdigit():
                raise ValueError(f"{scene / 'scene_gt.json'}: key {key!r} is not an image id")
            im_id = int(key)
            where_gt = f"{scene / 'scene_gt.json'} image {im_id}"
            if key not in cam_all:
                raise ValueError(f"{scene / 'scene_camera.json'}: no entry for image {im_id}")
            if key not in info_all:
                raise ValueError(f"{scene / 'scene_gt_info.json'}: no entry for image {im_id}")
            K, depth_scale = parse_camera(cam_all[key], f"{scene / 'scene_camera.json'} image {im_id}")
            world = parse_camera_pose(cam_all[key], f"{scene / 'scene_camera.json'} image {im_id}")
            gts, infos = gt_all[key], info_all[key]
            if not isinstance(gts, list) or not isinstance(infos, list) or len(gts) != len(infos):
                n_gt = len(gts) if isinstance(gts, list) else "?"
                n_info = len(infos) if isinstance(infos, list) else "?"
                raise ValueError(f"{scene}: image {im_id} has {n_gt} entries in scene_gt.json but {n_info} "
                                 "in scene_gt_info.json")
            rgb_path = None
            for gt_idx, (gt, info) in enumerate(zip(gts, infos)):
                R, t, obj_id = parse_pose(gt, f"{where_gt} entry {gt_idx}")
                self.n_instances += 1
                if known is not None and obj_id not in known:
                    raise ValueError(f"{where_gt} entry {gt_idx}: unknown obj_id {obj_id}; models_info.json "
                                     f"lists {sorted(known)}")
                if obj_ids is not None and obj_id not in obj_ids:
                    continue
                where_info = f"{scene / 'scene_gt_info.json'} image {im_id} entry {gt_idx}"
                for k in ("bbox_visib", "visib_fract", "px_count_visib"):
                    if k not in info:
                        raise ValueError(f"{where_info}: missing key {k!r}")
                visib = float(info["visib_fract"])
                if not 0.0 <= visib <= 1.0 + 1e-6:
                    raise ValueError(f"{where_info}: 'visib_fract' = {visib} lies outside [0, 1]")
                n_visib = int(info["px_count_visib"])
                if self.max_occlusion is not None and (n_visib <= 0 or visib < 1.0 - self.max_occlusion):
                    continue
                if rgb_path is None:
                    rgb_path = self._find_image(rgb_dir, im_id)
                bbox_obj = info.get("bbox_obj", info["bbox_visib"])
                out.append(BopRecord(
                    scene_id=scene_id, im_id=im_id, gt_idx=gt_idx, obj_id=obj_id, K=K.copy(), R=R, t=t,
                    bbox_obj=np.asarray(bbox_obj, dtype=np.int64).reshape(4),
                    bbox_visib=np.asarray(info["bbox_visib"], dtype=np.int64).reshape(4),
                    visib_fract=visib, px_count_visib=n_visib, rgb_path=rgb_path, depth_scale=depth_scale,
                    cam_R_w2c=None if world is None else world[0].copy(),
                    cam_t_w2c=None if world is None else world[1].copy()))
        return out

    @staticmethod
    def _find_image(rgb_dir: Path, im_id: int) -> Path:
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            p = rgb_dir / f"{im_id:06d}{ext}"
            if p.exists():
                return p
        raise FileNotFoundError(f"{rgb_dir}: no image for im_id {im_id} ({im_id:06d}.png or .jpg)")

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self.records[i]
        return self.records[i]

    def __iter__(self):
        return iter(self.records)

    def __repr__(self) -> str:
        return (f"BopDataset({str(self.root)!r}, split={self.split!r}: {len(self)} of {self.n_instances} "
                f"instances kept, objects {self.obj_ids})")


def find_models_dir(root) -> Path:
    """The models folder of a BOP dataset: the first of ``models``, ``models_cad``, ... under ``root``.

    Raises:
        FileNotFoundError: naming ``root`` and the folder names looked for.
    """
    root = Path(root)
    for name in _MODEL_DIRS:
        if (root / name).is_dir():
            return root / name
    raise FileNotFoundError(f"{root}: has no models folder (looked for {', '.join(_MODEL_DIRS)})")


def dataset_objects(root, *, names: dict[int, str] | None = None, obj_ids=None) -> list[ObjectModel]:
    """The objects a BOP dataset brings: its own meshes, symmetries and names, never another's.

    * A dataset written by :func:`kipode.data.synthetic.write_dataset` names the objects of its
      models folder (``models/kipode_objects.json``): kipode's procedural objects come back as
      :func:`kipode.objects.make_object` builds them (the exact meshes, so the same keypoints as
      the shipped model's); other objects (``render --models``) keep their recorded names.
    * Any other dataset: :func:`kipode.objects.load_bop_objects` on its models folder (names from
      ``names``, or :data:`kipode.objects.BOP_OBJECT_NAMES` for a known dataset, else ``obj_XXXXXX``).

    Args:
        root: the dataset folder.
        names: obj_id -> name, overriding the recorded or known names.
        obj_ids: only these objects (default: all the dataset has).

    Returns:
        ``ObjectModel`` objects sorted by obj_id.
    """
    models = find_models_dir(root)
    recorded: dict[int, str] = {}  # kipode's writer names the objects of its models folder
    if (models / "kipode_objects.json").is_file():
        recorded = {int(k): str(v) for k, v in read_json(models / "kipode_objects.json").items()}
    want = None if obj_ids is None else {int(i) for i in obj_ids}
    procedural = {i: n for i, n in recorded.items() if n in OBJECT_NAMES and OBJECT_NAMES.index(n) + 1 == i}
    if recorded and set(procedural) == set(recorded) and not names:
        ids = sorted(procedural if want is None else want)
        missing = sorted(set(ids) - set(procedural))
        if missing:
            raise ValueError(f"obj_ids: {missing} are not in the dataset {root}; it shows "
                             f"{sorted(procedural)}")
        return [make_object(procedural[i]) for i in ids]
    label = {**recorded, **(names or {})} or None
    ids = None if want is None else sorted(want)
    return load_bop_objects(models, names=label, obj_ids=ids)


#: What to fetch when no LM-O is at hand (the BOP'19 test images, the models and the base files).
LMO_DOWNLOAD = ("LM-O (Linemod-Occluded) in the BOP format: from the BOP benchmark's datasets page "
                "(bop.felk.cvut.cz/datasets), lmo_base.zip, lmo_models.zip and lmo_test_bop19.zip, "
                "unzipped into one folder; point KIPODE_BOP_ROOT at it")


def lmo_root(*, required: bool = False) -> Path | None:
    """The folder of a real LM-O dataset: ``$KIPODE_BOP_ROOT``, else ``shared/bop/lmo`` beside the
    repository (the slice the developers and CI read in place: never copied into the repository).

    Args:
        required: raise instead of returning ``None`` when neither exists.

    Returns:
        The folder (holding ``models/`` and ``test/``), or ``None``.

    Raises:
        FileNotFoundError: with ``required=True``, saying what to download (:data:`LMO_DOWNLOAD`).
    """
    env = os.environ.get("KIPODE_BOP_ROOT")
    candidates = [Path(env).expanduser()] if env else []
    candidates.append(Path(__file__).resolve().parents[3] / "shared" / "bop" / "lmo")
    for root in candidates:
        if (root / "models").is_dir() and (root / "test").is_dir():
            return root
    if required:
        looked = ", ".join(str(c) for c in candidates)
        raise FileNotFoundError(f"no LM-O dataset found (looked in {looked}); download {LMO_DOWNLOAD}")
    return None
