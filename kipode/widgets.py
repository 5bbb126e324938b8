"""The interactive pose explorer: heatmaps, likelihoods and Mollweide pictures under sliders.

The explorer shows one test crop of one object at a time. Three angles turn the object away
from its true pose (Euler angles in degrees, applied in the camera frame about the object's
centre: ``R = R_offset @ R_true``, see :func:`offset_rotation`); it then shows

* the crop beside the log-heatmaps of a few keypoints, with the keypoints projected at the
  turned pose (crosses) and at the true pose (circles);
* the pose's log-likelihood under the chosen approximation -- coupled (Eq. 6), independent
  (Eq. 4) or a temperature tau -- with the log-heatmap value of each keypoint, and the
  normalised log density of the rotation distribution at the turned pose and at the truth;
* the Mollweide picture of the rotation distribution (the truth as a ring, the turned pose
  as a cross), at the chosen HEALPix recursion.

Scheme. Two layers:

* :class:`ExplorerSession` holds the data and does the computing, with no widgets: the test
  items, their log-heatmaps (cached per item), the rotation distributions (an LRU cache of
  :data:`CACHE_SIZE` entries per (item, approximation, recursion)), the numbers of one view
  (:class:`ExplorerResult`) and its pictures as PNG bytes. Its methods take the item index, the
  approximation, the recursion and the offset angles explicitly, so it is tested (and can be
  scripted) without a browser or a widget.
* :class:`PoseExplorer` is a thin ipywidgets view over a session: every control's ``observe``
  calls :meth:`PoseExplorer.update`, which reads the controls, asks the session, and shows the
  result. Setting a control's ``value`` from Python fires the same callback as moving it in a
  browser, so tests drive it without one. Callbacks never raise into the front end: an
  exception is shown in an error area (CSS class ``kipode-error``) and logged with its
  traceback; the next successful update clears it.

Heatmaps come from a trained model when one is given, else from the *oracle* -- Gaussians
around the true projected keypoints (:func:`kipode.oracle.oracle_log_heatmaps`) -- so the
explorer works before a model exists and in quick mode.

CSS classes (a browser test finds the parts by them): ``kipode-explorer`` (the whole box),
``kipode-rx``, ``kipode-ry``, ``kipode-rz`` (the sliders), ``kipode-approx`` (the toggle),
``kipode-loglik`` (the likelihood text), ``kipode-heatmaps`` and ``kipode-mollweide`` (the
images), ``kipode-error`` (the error area).
"""

from __future__ import annotations

import html
import logging
import math
import operator
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Hashable, Mapping, Sequence
from dataclasses import dataclass

import torch

from kipode._checks import as_tensor
from kipode.approximations import parse_approximation
from kipode.camera import project, transform_points
from kipode.checkpoint import keypoints_from_meta, names_from_meta
from kipode.data.bop import BopDataset
from kipode.data.crops import CropDataset
from kipode.data.testset import synthetic_test_set
from kipode.distribution import LOG_UNIFORM, log_density_bound, rotation_distribution
from kipode.keypoints import default_keypoints
from kipode.likelihood import per_keypoint_log_likelihood as per_keypoint
from kipode.likelihood import pose_log_likelihood as pose_ll
from kipode.methods import load_method
from kipode.model import predict_log_heatmaps
from kipode.objects import OBJECT_NAMES
from kipode.oracle import oracle_log_heatmaps
from kipode.so3 import euler_to_rotmat
from kipode.viz import figure_to_png, mollweide_coordinates, plot_heatmaps, plot_so3_distribution

__all__ = ["CACHE_SIZE", "RECURSIONS", "ExplorerResult", "ExplorerSession", "PoseExplorer", "offset_rotation"]

log = logging.getLogger(__name__)

#: The HEALPix recursions the explorer offers (recursion 4 has 294 912 cells and takes seconds).
RECURSIONS = (1, 2, 3, 4)

#: Entries kept by a session's distribution cache and by its cache of Mollweide figures, each
#: keyed by (item, approximation, recursion); the least recently used entry is dropped first.
CACHE_SIZE = 4


def offset_rotation(rx: float, ry: float, rz: float, *, dtype=torch.float64) -> torch.Tensor:
    """The rotation ``Rz(rz) @ Ry(ry) @ Rx(rx)`` from angles in degrees (camera-frame axes).

    Extrinsic ``"xyz"`` Euler angles (:func:`kipode.so3.euler_to_rotmat`): first about the
    camera's x-axis (right), then y (down), then z (viewing direction).

    Args:
        rx, ry, rz: the angles about the camera's x, y and z axes, degrees.
        dtype: the floating dtype of the result.

    Returns:
        The rotation matrix, shape ``(3, 3)``.

    Example:
        >>> offset_rotation(0, 0, 90).round()
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]], dtype=torch.float64)
    """
    angles = torch.tensor([float(rx), float(ry), float(rz)], dtype=dtype)
    return euler_to_rotmat("xyz", angles, degrees=True)


class _LRUCache:
    """At most ``maxsize`` values by key; a look-up refreshes its key, the least recent is dropped.

    Args:
        maxsize: the most entries kept, a positive int.
    """

    def __init__(self, maxsize: int):
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise ValueError(f"cache_size: must be a positive int, got {maxsize!r}")
        self.maxsize = maxsize
        self._data: OrderedDict = OrderedDict()

    def __len__(self) -> int:
        return len(self._data)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def keys(self) -> list:
        """The keys, least recently used first."""
        return list(self._data)

    def get(self, key: Hashable, make: Callable[[], object]):
        """The value of ``key``, made by ``make()`` and stored when absent."""
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = make()
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def clear(self) -> None:
        """Drop every entry."""
        self._data.clear()


def _check_recursion(recursion) -> int:
    if isinstance(recursion, bool) or not isinstance(recursion, int) or recursion not in RECURSIONS:
        raise ValueError(f"recursion: the explorer runs at HEALPix recursion {RECURSIONS[0]} to "
                         f"{RECURSIONS[-1]}, got {recursion!r}")
    return recursion


def _check_angle(value, name: str) -> float:
    bad = isinstance(value, bool)
    try:
        angle = float(value)
    except (TypeError, ValueError):
        bad = True
    if bad or not math.isfinite(angle):
        raise ValueError(f"{name}: expected a finite angle in degrees, got {value!r}")
    return angle


@dataclass(frozen=True, eq=False)  # eq=False: tensors have no truth value
class ExplorerResult:
    """The numbers of one explorer view: an item turned by offset angles, under one approximation.

    Attributes:
        index: the item's index in :attr:`ExplorerSession.items`.
        obj_id: its object id.
        object: the object's name.
        approx: the approximation as parsed: ``"coupled"``, ``"independent"`` or a float tau.
        approx_label: its short name (``"coupled"``, ``"tau=4"``).
        recursion: the HEALPix recursion of the distribution.
        R: the turned pose's rotation ``R_offset @ R_true``, ``(3, 3)`` float64.
        log_likelihood: the turned pose's unnormalised log-likelihood (Eq. 6, Eq. 4 or tau), nats.
        per_keypoint: ``log p(k_i | I)`` of each keypoint at the turned pose, ``(N,)``.
        log_density: the rotation distribution's log density ``ln p(R | I)`` at the turned pose.
        log_density_true: the same at the true rotation.
        log_uniform: the uniform distribution's log density, ``-log(pi**2)``.
        log_density_bound: the largest log density the grid can hold, ``log(M / pi**2)``.
    """

    index: int
    obj_id: int
    object: str
    approx: str | float
    approx_label: str
    recursion: int
    R: torch.Tensor
    log_likelihood: float
    per_keypoint: torch.Tensor
    log_density: float
    log_density_true: float
    log_uniform: float
    log_density_bound: float


class ExplorerSession:
    """The explorer's data and computations, without widgets.

    Args:
        model: a ``KeypointUNet``; ``None`` uses oracle heatmaps (Gaussians of width
            ``oracle_sigma`` around the true projected keypoints).
        meta: the model's checkpoint metadata (its keypoints and names per object are used).
        records: the test crops: a crop dataset (``kipode.data.crops.CropDataset`` or any
            sequence of its item dicts), a sequence of BOP records (cropped here), or ``None``
            for a small synthetic test set made from ``seed``.
        seed: seed of the synthetic test set and of the crops.
        images_per_object: images of each object in the default synthetic set.
        keypoints: obj_id -> ``(N, 3)`` keypoints, metres; default: the model's, else the
            procedural objects' furthest-point keypoints.
        oracle_sigma: width in pixels of the oracle heatmaps.
        channels: the keypoints whose heatmaps are drawn.
        translation_steps: translation grid points per image axis over 10 mm (the paper: 11).
        cache_size: distributions (and Mollweide figures) kept, see :data:`CACHE_SIZE`.

    Attributes:
        items: the test crops, a list of dicts with ``"image"`` ``(3, r, r)``, ``"K"`` ``(3, 3)``,
            ``"R"`` ``(3, 3)``, ``"t"`` and ``"t_est"`` ``(3,)`` (metres), ``"obj_id"``,
            ``"keypoints_2d"`` ``(N, 2)`` (crop pixels).
        keypoints: obj_id -> ``(N, 3)`` float64 keypoints.
        names: obj_id -> object name.
        object_ids: the objects present in :attr:`items`, sorted.
        distribution_cache: the LRU cache of rotation distributions (``len``, ``maxsize``, ``keys()``).

    Raises:
        ValueError: no crops in ``records``, or an object without keypoints.

    Example::

        session = ExplorerSession(records=crops)              # oracle heatmaps
        result = session.evaluate(0, "coupled", 2, rx=20.0)
        result.log_likelihood, result.log_density, result.log_density_true
        png = session.mollweide_png(0, "coupled", 2, result.R)
    """

    @classmethod
    def from_checkpoint(cls, path=None, **options) -> ExplorerSession:
        """A session over a trained method (:func:`kipode.methods.load_method`; ``None``: the shipped
        model), with the other options of the constructor.

        Raises:
            ValueError: the checkpoint's method gives its density itself (IPDF): the explorer shows
                keypoint heatmaps and their likelihood, which only Ki-Pode's networks have.
        """
        method = load_method(path)
        if not method.uses_approximations:
            raise ValueError(f"path: {path} is a {method.name} network, whose density is its own; the "
                             "explorer shows keypoint heatmaps (a Ki-Pode model, or no model for the oracle)")
        return cls(method.network, method.meta, **options)

    def __init__(self, model=None, meta=None, *, records=None, seed: int = 0, images_per_object: int = 3,
                 keypoints: Mapping[int, torch.Tensor] | None = None, oracle_sigma: float = 1.5,
                 channels: Sequence[int] = (0, 1, 2), translation_steps: int = 11,
                 cache_size: int = CACHE_SIZE):
        self.model, self.meta, self.seed = model, meta, int(seed)
        self.oracle_sigma = float(oracle_sigma)
        self.channels = tuple(channels)
        self.translation_steps = int(translation_steps)
        self.distribution_cache = _LRUCache(cache_size)
        if keypoints is None:
            keypoints = keypoints_from_meta(meta) if meta is not None else default_keypoints()
        self.keypoints = {int(k): as_tensor(v, "keypoints").to(torch.float64) for k, v in keypoints.items()}
        self.names = {i + 1: n for i, n in enumerate(OBJECT_NAMES)}
        self.names.update(names_from_meta(meta))
        self.items = self._load_items(records, images_per_object)
        self._by_object: dict[int, list[int]] = {}
        for i, item in enumerate(self.items):
            self._by_object.setdefault(int(item["obj_id"]), []).append(i)
        missing = sorted(set(self._by_object) - set(self.keypoints))
        if missing:
            raise ValueError(f"keypoints: none for obj_id {missing}; have {sorted(self.keypoints)}")
        self.object_ids = tuple(sorted(self._by_object))
        self._heatmaps: dict[int, torch.Tensor] = {}
        self._heatmap_figure = None  # (index, Figure, markers) of the last image drawn
        self._mollweide_figures = _LRUCache(cache_size)  # (index, approx, recursion) -> (Figure, marker)

    # ------------------------------------------------------------------ data

    def _load_items(self, records, images_per_object: int) -> list[dict]:
        crop_size = int(self.meta.get("crop_size", 64)) if isinstance(self.meta, Mapping) else 64
        if records is None:
            root = synthetic_test_set(self.seed, images_per_object, progress=False)
            bop = BopDataset(root, split="test")
            records = [bop[i] for i in range(len(bop))]
        records = list(records) if not hasattr(records, "__getitem__") else records
        n = len(records)
        if n == 0:
            raise ValueError("records: no test crops to explore")
        if not isinstance(records[0], Mapping):  # BOP records: crop them with the paper's protocol

            records = CropDataset(records, self.keypoints, crop_size=crop_size, augment=False,
                                  seed=self.seed, position_noise=0.010)
        return [dict(records[i]) for i in range(n)]

    def _check_index(self, index) -> int:
        n = len(self.items)
        try:
            i = None if isinstance(index, bool) else operator.index(index)
        except TypeError:
            i = None
        if i is None or not 0 <= i < n:
            raise ValueError(f"index: expected an int in 0..{n - 1} (an item of the {n} test crops), "
                             f"got {index!r}")
        return i

    def indices(self, obj_id: int) -> list[int]:
        """The indices in :attr:`items` of the crops of object ``obj_id``, in order.

        Raises:
            ValueError: naming ``obj_id`` and listing the objects present.
        """
        if obj_id not in self._by_object:
            raise ValueError(f"obj_id: no test crops of object {obj_id!r}; have {list(self.object_ids)}")
        return list(self._by_object[obj_id])

    def object_name(self, obj_id: int) -> str:
        """The name of object ``obj_id`` (``"obj_000007"`` for an id without one)."""
        return self.names.get(int(obj_id), f"obj_{int(obj_id):06d}")

    @property
    def max_keypoints(self) -> int:
        """The largest number of keypoints of any object (the largest useful tau)."""
        return max(int(v.shape[0]) for v in self.keypoints.values())

    # ------------------------------------------------------------------ computations

    def log_heatmaps(self, index: int) -> torch.Tensor:
        """The log-heatmaps of item ``index`` (the model's, else the oracle's; cached per item).

        Returns:
            ``(N, r, r)`` float32 log-softmax heatmaps, ``[i, v, u]``.

        Raises:
            ValueError: naming ``index`` when it is not an item's index.
        """
        index = self._check_index(index)
        if index not in self._heatmaps:
            item = self.items[index]
            image = as_tensor(item["image"], "image").to(torch.float32)
            if self.model is None:
                h = oracle_log_heatmaps(as_tensor(item["keypoints_2d"], "keypoints_2d").double(),
                                        image.shape[-1], self.oracle_sigma)
            else:
                h = predict_log_heatmaps(self.model, image[None], int(item["obj_id"]))[0].cpu()
            self._heatmaps[index] = h.to(torch.float32)
        return self._heatmaps[index]

    def distribution(self, index: int, approx, recursion: int):
        """The rotation distribution of item ``index`` (LRU-cached per approximation and recursion).

        The translation grid is centred on the item's position estimate ``t_est``.

        Args:
            index: the item's index in :attr:`items`.
            approx: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4) or a tau > 0.
            recursion: the HEALPix recursion, one of :data:`RECURSIONS`.

        Returns:
            A :class:`kipode.distribution.RotationDistribution`; the same object for a repeated
            query while it is in the cache.

        Raises:
            ValueError: naming ``index``, ``approx`` or ``recursion``.
        """
        key = (self._check_index(index), parse_approximation(approx), _check_recursion(recursion))
        return self.distribution_cache.get(key, lambda: self._make_distribution(*key))

    def _make_distribution(self, index: int, approx, recursion: int):
        item = self.items[index]
        return rotation_distribution(
            self.log_heatmaps(index), self.keypoints[int(item["obj_id"])],
            as_tensor(item["K"], "K").double(), as_tensor(item["t_est"], "t_est").double(),
            recursion=recursion, approx=approx, translation_steps=self.translation_steps)

    def pose(self, index: int, rx: float = 0.0, ry: float = 0.0, rz: float = 0.0) -> torch.Tensor:
        """The rotation of item ``index`` turned by offset angles: ``offset_rotation(rx, ry, rz) @ R_true``.

        Args:
            index: the item's index in :attr:`items`.
            rx, ry, rz: offset angles in degrees about the camera's axes (see :func:`offset_rotation`).

        Returns:
            ``(3, 3)`` float64 rotation ``cam_R_obj``.

        Raises:
            ValueError: naming ``index``, ``rx``, ``ry`` or ``rz``.
        """
        R_true = as_tensor(self.items[self._check_index(index)]["R"], "R").double()
        angles = [_check_angle(v, name) for v, name in ((rx, "rx"), (ry, "ry"), (rz, "rz"))]
        return offset_rotation(*angles) @ R_true

    def evaluate(self, index: int, approx, recursion: int, *, rx: float = 0.0, ry: float = 0.0,
                 rz: float = 0.0) -> ExplorerResult:
        """The numbers of one view: item ``index`` turned by ``(rx, ry, rz)`` under ``approx``.

        Args:
            index: the item's index in :attr:`items`.
            approx: ``"coupled"`` (Eq. 6), ``"independent"`` (Eq. 4) or a tau > 0.
            recursion: the HEALPix recursion of the distribution, one of :data:`RECURSIONS`.
            rx, ry, rz: offset angles in degrees about the camera's axes; all 0 is the true pose.

        Returns:
            An :class:`ExplorerResult`.

        Raises:
            ValueError: naming ``index``, ``approx``, ``recursion``, ``rx``, ``ry`` or ``rz``.
        """
        index, approx = self._check_index(index), parse_approximation(approx)
        recursion = _check_recursion(recursion)
        R = self.pose(index, rx, ry, rz)
        item = self.items[index]
        oid = int(item["obj_id"])
        kp3d = self.keypoints[oid]
        K = as_tensor(item["K"], "K").double()
        R_true = as_tensor(item["R"], "R").double()
        t_true = as_tensor(item["t"], "t").double()
        logh = self.log_heatmaps(index)
        per_kp = per_keypoint(logh, kp3d, R, t_true, K)  # (N,)
        total = float(pose_ll(logh, kp3d, R, t_true, K, approx=approx))
        dist = self.distribution(index, approx, recursion)
        return ExplorerResult(
            index=index, obj_id=oid, object=self.object_name(oid), approx=approx,
            approx_label=approx.name, recursion=recursion, R=R, log_likelihood=total,
            per_keypoint=per_kp.detach().clone(), log_density=float(dist.log_likelihood(R)),
            log_density_true=float(dist.log_likelihood(R_true)), log_uniform=LOG_UNIFORM,
            log_density_bound=log_density_bound(recursion))

    # ------------------------------------------------------------------ pictures
    # The figure of the last image (and of the last few distributions) is kept: a call that only
    # turns the pose moves the markers and redraws, instead of building the axes again.

    def heatmap_png(self, index: int, R) -> bytes:
        """The crop beside the log-heatmaps of :attr:`channels`, keypoints marked, as PNG.

        Crosses mark the keypoints projected at rotation ``R``, circles at the true pose (both
        at the true position).

        Args:
            index: the item's index in :attr:`items`.
            R: the turned pose's rotation, ``(3, 3)``.

        Returns:
            PNG bytes (72 dpi).

        Raises:
            ValueError: naming ``index``.
        """
        from matplotlib.figure import Figure

        index = self._check_index(index)
        item = self.items[index]
        kp3d = self.keypoints[int(item["obj_id"])]
        K = as_tensor(item["K"], "K").double()
        t_true = as_tensor(item["t"], "t").double()
        if self._heatmap_figure is None or self._heatmap_figure[0] != index:
            R_true = as_tensor(item["R"], "R").double()
            kp_true = project(transform_points(R_true, t_true, kp3d), K)  # (N, 2)
            fig = Figure(figsize=(2.0 * (1 + len(self.channels)), 2.2), dpi=72)
            plot_heatmaps(item["image"], self.log_heatmaps(index), None, self.channels,
                          reference_2d=kp_true, fig=fig)
            axes = fig.axes
            markers = []
            for k, c in enumerate(self.channels):  # a cross at the turned pose's keypoint c
                for ax in (axes[k + 1], axes[0]):
                    (line,) = ax.plot([], [], "+", color=f"C{k % 10}", ms=9, mew=1.8)
                    markers.append((c, line))
            self._heatmap_figure = (index, fig, markers)
        _, fig, markers = self._heatmap_figure
        R = as_tensor(R, "R").double()
        kp_pose = project(transform_points(R, t_true, kp3d), K).detach().cpu().numpy()  # (N, 2)
        for c, line in markers:
            line.set_data([kp_pose[c, 0]], [kp_pose[c, 1]])
        return figure_to_png(fig, close=False)

    def mollweide_png(self, index: int, approx, recursion: int, R) -> bytes:
        """The Mollweide picture of the item's rotation distribution, the truth ringed, ``R`` crossed.

        Args:
            index: the item's index in :attr:`items`.
            approx: ``"coupled"``, ``"independent"`` or a tau > 0.
            recursion: the HEALPix recursion, one of :data:`RECURSIONS`.
            R: the turned pose's rotation, ``(3, 3)``.

        Returns:
            PNG bytes (72 dpi).

        Raises:
            ValueError: naming ``index``, ``approx`` or ``recursion``.
        """

        key = (self._check_index(index), parse_approximation(approx), _check_recursion(recursion))
        dist = self.distribution(*key)
        fig, query = self._mollweide_figures.get(key, lambda: self._mollweide_figure(key, dist))
        lon, lat, _ = mollweide_coordinates(as_tensor(R, "R").double())
        query.set_offsets([[float(lon), float(lat)]])
        return figure_to_png(fig, close=False)

    def _mollweide_figure(self, key: tuple, dist):
        from matplotlib.figure import Figure

        index, approx, recursion = key
        R_true = as_tensor(self.items[index]["R"], "R").double()
        fig = Figure(figsize=(5.6, 3.1), dpi=72)
        ax = fig.add_subplot(111, projection="mollweide")
        plot_so3_distribution(dist.grid, dist.mass, rotation_true=R_true, ax=ax,
                              title=f"p(R | I), recursion {recursion}, {approx.name}")
        query = ax.scatter([0.0], [0.0], s=70, marker="x", c="black", linewidths=1.6, zorder=5)
        return fig, query


# The session's attributes a PoseExplorer reads through (``explorer.items`` is ``explorer.session.items``).
_SESSION_ATTRIBUTES = frozenset({"model", "meta", "seed", "oracle_sigma", "channels", "translation_steps",
                                 "keypoints", "names", "items"})


class PoseExplorer:
    """An ipywidgets explorer of Ki-Pode's heatmaps, likelihoods and rotation distributions.

    A thin view over an :class:`ExplorerSession`: it builds the controls, calls the session
    on every change and shows its results.

    Args:
        model: a ``KeypointUNet``; ``None`` uses oracle heatmaps (Gaussians of width
            ``oracle_sigma`` around the true projected keypoints).
        meta: the model's checkpoint metadata (its keypoints per object are used).
        records: the test crops: a crop dataset (``kipode.data.crops.CropDataset`` or any
            sequence of its item dicts), a sequence of BOP records (cropped here), or ``None``
            for a small synthetic test set made from ``seed``.
        seed: seed of the synthetic test set and of the crops.
        recursion: the HEALPix recursion the explorer starts at (1-4).
        images_per_object: images of each object in the default synthetic set.
        keypoints: obj_id -> ``(N, 3)`` keypoints; default: the model's, else the procedural
            objects' furthest-point keypoints.
        oracle_sigma: width in pixels of the oracle heatmaps.
        channels: the keypoints whose heatmaps are drawn.
        translation_steps: translation grid points per image axis over 10 mm (the paper: 11).

    Attributes:
        session: the :class:`ExplorerSession` behind the view (``model``, ``meta``, ``seed``,
            ``keypoints``, ``names``, ``items``, ``channels``, ... read through to it).
        widget: the ``ipywidgets.VBox`` (displayed by ``_ipython_display_``).
        object_dropdown, image_slider, rx, ry, rz, approx_toggle, tau_slider,
        recursion_slider, reset_button: the controls.
        heatmap_image, mollweide_image: ``ipywidgets.Image`` (PNG).
        loglik_label: ``ipywidgets.HTML`` with the log-likelihoods.
        error_html: ``ipywidgets.HTML``, empty unless the last update failed.
        result: the :class:`ExplorerResult` of the last successful update.
        state: the numbers of the last successful update (a dict: ``object``, ``obj_id``,
            ``index``, ``approx``, ``recursion``, ``R``, ``log_likelihood``, ``per_keypoint``,
            ``log_density``, ``log_density_true``, ``seconds``).

    Raises:
        ValueError: a recursion outside 1-4, no crops in ``records``, an object without keypoints.

    Example (in a notebook; the last line displays it)::

        explorer = PoseExplorer.from_checkpoint(seed=1)  # the shipped model; PoseExplorer() for the oracle
        explorer.rx.value = 20.0                         # what dragging the slider does
        explorer.state["log_likelihood"], explorer.state["log_density"]
        explorer
    """

    def __init__(self, model=None, meta=None, *, records=None, seed: int = 0, recursion: int = 2,
                 images_per_object: int = 3, keypoints: Mapping[int, torch.Tensor] | None = None,
                 oracle_sigma: float = 1.5, channels: Sequence[int] = (0, 1, 2), translation_steps: int = 11):
        _check_recursion(recursion)  # before the (slow) test set is made
        session = ExplorerSession(model, meta, records=records, seed=seed,
                                  images_per_object=images_per_object, keypoints=keypoints,
                                  oracle_sigma=oracle_sigma, channels=channels,
                                  translation_steps=translation_steps)
        self._attach(session, recursion)

    @classmethod
    def from_checkpoint(cls, path=None, *, recursion: int = 2, **options) -> PoseExplorer:
        """An explorer over a trained method's checkpoint (``None``: the shipped model);
        :meth:`ExplorerSession.from_checkpoint` takes ``options``."""
        _check_recursion(recursion)
        return cls.from_session(ExplorerSession.from_checkpoint(path, **options), recursion=recursion)

    @classmethod
    def from_session(cls, session: ExplorerSession, *, recursion: int = 2) -> PoseExplorer:
        """A view over an existing session (sharing its caches).

        Args:
            session: the session to show.
            recursion: the HEALPix recursion the explorer starts at (1-4).
        """
        _check_recursion(recursion)
        self = cls.__new__(cls)
        self._attach(session, recursion)
        return self

    def _attach(self, session: ExplorerSession, recursion: int) -> None:
        self.session = session
        self.result: ExplorerResult | None = None
        self.state: dict = {}
        self._suspended = False
        self._build_widgets(recursion)
        self.update()

    def __getattr__(self, name: str):
        # Only reached when normal look-up fails: read the session's data attributes through.
        if name in _SESSION_ATTRIBUTES and "session" in self.__dict__:
            return getattr(self.session, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    # ------------------------------------------------------------------ widgets

    def _build_widgets(self, recursion: int) -> None:
        import ipywidgets as W

        s = self.session
        obj_ids = list(s.object_ids)
        options = [(f"{s.object_name(o)} (id {o})", o) for o in obj_ids]
        n_kp = s.max_keypoints
        self.object_dropdown = W.Dropdown(options=options, value=obj_ids[0], description="object")
        self.image_slider = W.IntSlider(value=0, min=0, max=len(s.indices(obj_ids[0])) - 1,
                                        description="image", continuous_update=False)
        slider = dict(min=-180.0, max=180.0, step=1.0, value=0.0, continuous_update=False,
                      readout_format=".0f")
        self.rx = W.FloatSlider(description="rx (deg)", **slider)
        self.ry = W.FloatSlider(description="ry (deg)", **slider)
        self.rz = W.FloatSlider(description="rz (deg)", **slider)
        self.approx_toggle = W.ToggleButtons(options=["coupled", "independent", "tau"], value="coupled",
                                             description="approx")
        self.tau_slider = W.FloatSlider(value=min(4.0, float(n_kp)), min=1.0, max=float(n_kp), step=0.5,
                                        description="tau", continuous_update=False, disabled=True)
        self.recursion_slider = W.IntSlider(value=recursion, min=RECURSIONS[0], max=RECURSIONS[-1],
                                            description="recursion", continuous_update=False)
        self.loglik_label = W.HTML(value="")
        self.heatmap_image = W.Image(format="png")
        self.mollweide_image = W.Image(format="png")
        self.error_html = W.HTML(value="")
        self.reset_button = W.Button(description="reset pose")
        self.reset_button.on_click(lambda _: self._guarded(self.reset_pose))

        self.widget = W.VBox([
            W.HBox([self.object_dropdown, self.image_slider, self.reset_button]),
            W.HBox([self.rx, self.ry, self.rz]),
            W.HBox([self.approx_toggle, self.tau_slider, self.recursion_slider]),
            self.loglik_label,
            # Wrap instead of squeezing: side by side when the window is wide enough, each
            # picture at its own aspect ratio (a plain HBox stretched the heatmaps vertically).
            W.HBox([self.heatmap_image, self.mollweide_image],
                   layout=W.Layout(flex_flow="row wrap", align_items="flex-start")),
            self.error_html,
        ])
        for w, cls in [(self.widget, "kipode-explorer"), (self.rx, "kipode-rx"), (self.ry, "kipode-ry"),
                       (self.rz, "kipode-rz"), (self.approx_toggle, "kipode-approx"),
                       (self.loglik_label, "kipode-loglik"), (self.heatmap_image, "kipode-heatmaps"),
                       (self.mollweide_image, "kipode-mollweide"), (self.error_html, "kipode-error")]:
            w.add_class(cls)
        self.object_dropdown.observe(self._on_object, names="value")
        for w in (self.image_slider, self.rx, self.ry, self.rz, self.approx_toggle, self.tau_slider,
                  self.recursion_slider):
            w.observe(self._on_change, names="value")

    def _ipython_display_(self):
        from IPython.display import display

        display(self.widget)

    # ------------------------------------------------------------------ callbacks

    def _guarded(self, fn) -> None:
        """Run ``fn``; on an exception show it in the error area and log it, never raise."""
        try:
            fn()
        except Exception as err:  # a callback must not fail silently in the front end
            log.exception("PoseExplorer: update failed")
            tb = "".join(traceback.format_exception(type(err), err, err.__traceback__, limit=-4))
            head = html.escape(f"{type(err).__name__}: {err}")
            self.error_html.value = (f"<pre style='color:#b00020;white-space:pre-wrap'>{head}\n"
                                     f"{html.escape(tb)}</pre>")

    def _on_change(self, change=None) -> None:
        if not self._suspended:
            self._guarded(self.update)

    def _on_object(self, change=None) -> None:
        def go():
            self._suspended = True
            try:
                n = len(self.session.indices(self.object_dropdown.value))
                self.image_slider.value = 0
                self.image_slider.max = n - 1
            finally:
                self._suspended = False
            self.update()

        self._guarded(go)

    def reset_pose(self) -> None:
        """Set the three rotation sliders back to 0 (the true pose) and update once."""
        self._suspended = True
        try:
            self.rx.value = self.ry.value = self.rz.value = 0.0
        finally:
            self._suspended = False
        self.update()

    @property
    def approx(self):
        """The chosen approximation: ``"coupled"``, ``"independent"`` or tau (a float)."""
        choice = self.approx_toggle.value
        return float(self.tau_slider.value) if choice == "tau" else choice

    @property
    def index(self) -> int:
        """The index in :attr:`items` of the shown crop."""
        ids = self.session.indices(self.object_dropdown.value)
        return ids[min(int(self.image_slider.value), len(ids) - 1)]

    def update(self) -> None:
        """Recompute the numbers and pictures from the controls' values (raises on failure;
        the callbacks wrap it)."""
        start = time.perf_counter()
        self.tau_slider.disabled = self.approx_toggle.value != "tau"
        idx, approx, recursion = self.index, self.approx, int(self.recursion_slider.value)
        result = self.session.evaluate(idx, approx, recursion, rx=self.rx.value, ry=self.ry.value,
                                       rz=self.rz.value)
        heat_png = self.session.heatmap_png(idx, result.R)
        moll_png = self.session.mollweide_png(idx, approx, recursion, result.R)

        self.loglik_label.value = _loglik_html(result)
        self.heatmap_image.value = heat_png
        self.mollweide_image.value = moll_png
        self.error_html.value = ""
        self.result = result
        self.state = {
            "object": result.object, "obj_id": result.obj_id, "index": idx, "approx": approx,
            "recursion": recursion, "R": result.R, "log_likelihood": result.log_likelihood,
            "per_keypoint": result.per_keypoint, "log_density": result.log_density,
            "log_density_true": result.log_density_true, "seconds": time.perf_counter() - start,
        }


def _loglik_html(r: ExplorerResult) -> str:
    """The likelihood text of a view (HTML): the pose's log-likelihood, the log densities, per keypoint."""
    # keypoints named as in the paper and kipode.viz, k_1 ... k_N
    kp_text = ", ".join(f"k<sub>{i + 1}</sub>: {float(v):.3f}" for i, v in enumerate(r.per_keypoint))
    eq = {"coupled": ", Eq. 6", "independent": ", Eq. 4"}.get(str(r.approx), "")
    return (
        f"<div><b>log-likelihood</b> of the turned pose: <b>{r.log_likelihood:.3f}</b> "
        f"({html.escape(r.approx_label)}{eq}, unnormalised)</div>"
        f"<div>log density ln p(R | I) at its grid cell: {r.log_density:.3f} &nbsp; at the truth: "
        f"{r.log_density_true:.3f} &nbsp; (uniform {r.log_uniform:.3f}, "
        f"upper bound {r.log_density_bound:.3f})</div>"
        f"<div style='font-size:85%'>per keypoint log p(k<sub>i</sub> | I): {kp_text}</div>")
