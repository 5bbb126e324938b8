"""The interactive pose explorer: heatmaps, likelihoods and Mollweide pictures under sliders.

:class:`PoseExplorer` shows one test crop of one object at a time. Three sliders turn the
object away from its true pose (Euler angles in degrees, applied in the camera frame about
the object's centre: ``R = R_offset @ R_true``); the explorer then shows

* the crop beside the log-heatmaps of a few keypoints, with the keypoints projected at the
  turned pose (crosses) and at the true pose (circles);
* the pose's log-likelihood under the chosen approximation -- coupled (Eq. 6), independent
  (Eq. 4) or a temperature tau -- with the log-heatmap value of each keypoint, and the
  normalised log density of the rotation distribution at the turned pose and at the truth;
* the Mollweide picture of the rotation distribution (the truth as a ring, the turned pose
  as a cross), at the chosen HEALPix recursion.

Scheme. The explorer is plain Python around ipywidgets: every control's ``observe`` calls
:meth:`PoseExplorer.update`, which recomputes from the controls' values. Setting a control's
``value`` from Python fires the same callback as moving it in a browser, so tests drive it
without one. Callbacks never raise into the front end: an exception is shown in an error
area (CSS class ``kipode-error``) and logged with its traceback; the next successful update
clears it. Heatmaps are cached per image and distributions per (image, approximation,
recursion), so an update at recursion 2 takes a fraction of a second.

Heatmaps come from a trained model when one is given, else from the *oracle* -- Gaussians
around the true projected keypoints (:func:`kipode.evaluate.oracle_log_heatmaps`) -- so the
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
import time
import traceback
from collections import OrderedDict
from collections.abc import Mapping, Sequence

import ipywidgets as W
import torch

from kipode._checks import as_tensor
from kipode.camera import project, transform_points

__all__ = ["PoseExplorer", "offset_rotation"]

log = logging.getLogger(__name__)


def offset_rotation(rx: float, ry: float, rz: float, *, dtype=torch.float64) -> torch.Tensor:
    """The rotation ``Rz(rz) @ Ry(ry) @ Rx(rx)`` from angles in degrees (camera-frame axes).

    Example:
        >>> offset_rotation(0, 0, 90).round()
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]], dtype=torch.float64)
    """
    a, b, c = (math.radians(float(v)) for v in (rx, ry, rz))
    Rx = torch.tensor([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]], dtype=dtype)
    Ry = torch.tensor([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]], dtype=dtype)
    Rz = torch.tensor([[math.cos(c), -math.sin(c), 0], [math.sin(c), math.cos(c), 0], [0, 0, 1]], dtype=dtype)
    return Rz @ Ry @ Rx


def _png(fig) -> bytes:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    return buf.getvalue()


class PoseExplorer:
    """An ipywidgets explorer of Ki-Pode's heatmaps, likelihoods and rotation distributions.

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
        widget: the ``ipywidgets.VBox`` (displayed by ``_ipython_display_``).
        object_dropdown, image_slider, rx, ry, rz, approx_toggle, tau_slider,
        recursion_slider: the controls.
        heatmap_image, mollweide_image: ``ipywidgets.Image`` (PNG).
        loglik_label: ``ipywidgets.HTML`` with the log-likelihoods.
        error_html: ``ipywidgets.HTML``, empty unless the last update failed.
        state: the numbers of the last successful update (a dict).

    Example (in a notebook; the last line displays it)::

        from kipode.checkpoint import load_model
        explorer = PoseExplorer(*load_model(), seed=1)   # the shipped model; PoseExplorer() for the oracle
        explorer.rx.value = 20.0                         # what dragging the slider does
        explorer.state["log_likelihood"], explorer.state["log_density"]
        explorer
    """

    def __init__(self, model=None, meta=None, *, records=None, seed: int = 0, recursion: int = 2,
                 images_per_object: int = 3, keypoints: Mapping[int, torch.Tensor] | None = None,
                 oracle_sigma: float = 1.5, channels: Sequence[int] = (0, 1, 2), translation_steps: int = 11):
        from kipode.evaluate import _keypoints_from_meta, _names_from_meta, default_keypoints

        if not isinstance(recursion, int) or not 1 <= recursion <= 4:
            raise ValueError(f"recursion: the explorer runs at HEALPix recursion 1 to 4, got {recursion!r}")
        self.model, self.meta, self.seed = model, meta, int(seed)
        self.oracle_sigma = float(oracle_sigma)
        self.channels = tuple(channels)
        self.translation_steps = int(translation_steps)
        if keypoints is None:
            keypoints = _keypoints_from_meta(meta) if meta is not None else default_keypoints()
        self.keypoints = {int(k): as_tensor(v, "keypoints").to(torch.float64) for k, v in keypoints.items()}
        self.names = _names_from_meta(meta) or {}
        self.items = self._load_items(records, images_per_object)
        self._by_object: dict[int, list[int]] = {}
        for i, item in enumerate(self.items):
            self._by_object.setdefault(int(item["obj_id"]), []).append(i)
        if not self._by_object:
            raise ValueError("records: no test crops to explore")
        missing = sorted(set(self._by_object) - set(self.keypoints))
        if missing:
            raise ValueError(f"keypoints: none for obj_id {missing}; have {sorted(self.keypoints)}")
        self._heatmaps: dict[int, torch.Tensor] = {}
        self._dists: dict[tuple, object] = {}
        self._heat_fig = None  # (index, Figure, markers) of the shown image
        self._moll_figs: OrderedDict = OrderedDict()  # (index, approx, recursion) -> (Figure, marker)
        self.state: dict = {}
        self._suspended = False
        self._build_widgets(recursion)
        self.update()

    # ------------------------------------------------------------------ data

    def _load_items(self, records, images_per_object: int) -> list[dict]:
        crop_size = int(self.meta.get("crop_size", 64)) if isinstance(self.meta, Mapping) else 64
        if records is None:
            from kipode.data.bop import BopDataset
            from kipode.evaluate import synthetic_test_set

            root = synthetic_test_set(self.seed, images_per_object, progress=False)
            bop = BopDataset(root, split="test")
            records = [bop[i] for i in range(len(bop))]
        records = list(records) if not hasattr(records, "__getitem__") else records
        n = len(records)
        if n == 0:
            raise ValueError("records: empty")
        first = records[0]
        if not isinstance(first, Mapping):  # BOP records: crop them with the paper's protocol
            from kipode.data.crops import CropDataset

            records = CropDataset(records, self.keypoints, crop_size=crop_size, augment=False,
                                  seed=self.seed, position_noise=0.010)
        return [dict(records[i]) for i in range(n)]

    def _log_heatmaps(self, index: int) -> torch.Tensor:
        """Log-heatmaps ``(N, r, r)`` of item ``index`` (cached)."""
        if index not in self._heatmaps:
            item = self.items[index]
            image = as_tensor(item["image"], "image").to(torch.float32)
            if self.model is None:
                from kipode.evaluate import oracle_log_heatmaps

                h = oracle_log_heatmaps(as_tensor(item["keypoints_2d"], "keypoints_2d").double(),
                                        image.shape[-1], self.oracle_sigma)
            else:
                from kipode.model import predict_log_heatmaps

                h = predict_log_heatmaps(self.model, image[None], int(item["obj_id"]))[0].cpu()
            self._heatmaps[index] = h.to(torch.float32)
        return self._heatmaps[index]

    def _distribution(self, index: int, approx, recursion: int):
        """The rotation distribution of item ``index`` (cached per approximation and recursion)."""
        key = (index, approx, recursion)
        if key not in self._dists:
            from kipode.distribution import rotation_distribution

            item = self.items[index]
            self._dists[key] = rotation_distribution(
                self._log_heatmaps(index), self.keypoints[int(item["obj_id"])],
                as_tensor(item["K"], "K").double(), as_tensor(item["t_est"], "t_est").double(),
                recursion=recursion, approx=approx, translation_steps=self.translation_steps)
        return self._dists[key]

    # ------------------------------------------------------------------ pictures
    # The figure of the shown image (and of the last few distributions) is kept: an update that
    # only turns the pose moves the markers and redraws, instead of building the axes again.

    def _heatmap_png(self, idx, item, logh, kp3d, R_true, t_true, K, kp_pose) -> bytes:
        from matplotlib.figure import Figure

        from kipode.viz import plot_heatmaps

        if self._heat_fig is None or self._heat_fig[0] != idx:
            kp_true = project(transform_points(R_true, t_true, kp3d), K)
            fig = Figure(figsize=(2.0 * (1 + len(self.channels)), 2.2), dpi=72)
            plot_heatmaps(item["image"], logh, None, self.channels, reference_2d=kp_true, fig=fig)
            axes = fig.axes
            markers = []
            for k, c in enumerate(self.channels):  # a cross at the turned pose's keypoint c
                for ax in (axes[k + 1], axes[0]):
                    (line,) = ax.plot([], [], "+", color=f"C{k % 10}", ms=9, mew=1.8)
                    markers.append((c, line))
            self._heat_fig = (idx, fig, markers)
        _, fig, markers = self._heat_fig
        for c, line in markers:
            line.set_data([kp_pose[c, 0]], [kp_pose[c, 1]])
        return _png(fig)

    def _mollweide_png(self, key, dist, R_true, R, label: str) -> bytes:
        from matplotlib.figure import Figure

        from kipode.viz import mollweide_coordinates, plot_so3_distribution

        if key not in self._moll_figs:
            fig = Figure(figsize=(5.6, 3.1), dpi=72)
            ax = fig.add_subplot(111, projection="mollweide")
            plot_so3_distribution(dist.grid, dist.mass, rotation_true=R_true, ax=ax,
                                  title=f"p(R | I), recursion {key[2]}, {label}")
            query = ax.scatter([0.0], [0.0], s=70, marker="x", c="black", linewidths=1.6, zorder=5)
            self._moll_figs[key] = (fig, query)
            while len(self._moll_figs) > 4:  # keep the last few: switching back and forth is instant
                self._moll_figs.popitem(last=False)
        self._moll_figs.move_to_end(key)
        fig, query = self._moll_figs[key]
        lon, lat, _ = mollweide_coordinates(R)
        query.set_offsets([[float(lon), float(lat)]])
        return _png(fig)

    # ------------------------------------------------------------------ widgets

    def _build_widgets(self, recursion: int) -> None:
        obj_ids = sorted(self._by_object)
        options = [(f"{self.names.get(o, f'obj_{o:06d}')} (id {o})", o) for o in obj_ids]
        n_kp = max(int(v.shape[0]) for v in self.keypoints.values())
        self.object_dropdown = W.Dropdown(options=options, value=obj_ids[0], description="object")
        self.image_slider = W.IntSlider(value=0, min=0, max=len(self._by_object[obj_ids[0]]) - 1,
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
        self.recursion_slider = W.IntSlider(value=recursion, min=1, max=4, description="recursion",
                                            continuous_update=False)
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
                n = len(self._by_object[self.object_dropdown.value])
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
        ids = self._by_object[self.object_dropdown.value]
        return ids[min(int(self.image_slider.value), len(ids) - 1)]

    def update(self) -> None:
        """Recompute the numbers and pictures from the controls' values (raises on failure;
        the callbacks wrap it)."""
        from kipode.evaluate import UNIFORM_LL, approx_label, upper_bound
        from kipode.likelihood import per_keypoint_log_likelihood, pose_log_likelihood
        start = time.perf_counter()
        self.tau_slider.disabled = self.approx_toggle.value != "tau"
        idx, approx, recursion = self.index, self.approx, int(self.recursion_slider.value)
        item = self.items[idx]
        oid = int(item["obj_id"])
        kp3d = self.keypoints[oid]
        K = as_tensor(item["K"], "K").double()
        R_true = as_tensor(item["R"], "R").double()
        t_true = as_tensor(item["t"], "t").double()
        R = offset_rotation(self.rx.value, self.ry.value, self.rz.value) @ R_true
        logh = self._log_heatmaps(idx)

        per_kp = per_keypoint_log_likelihood(logh, kp3d, R, t_true, K)  # (N,)
        total = float(pose_log_likelihood(logh, kp3d, R, t_true, K, approx=approx))
        dist = self._distribution(idx, approx, recursion)
        ll_pose = float(dist.log_likelihood(R))
        ll_true = float(dist.log_likelihood(R_true))

        kp_pose = project(transform_points(R, t_true, kp3d), K).detach().cpu().numpy()
        heat_png = self._heatmap_png(idx, item, logh, kp3d, R_true, t_true, K, kp_pose)
        moll_png = self._mollweide_png((idx, approx, recursion), dist, R_true, R, approx_label(approx))

        name = self.names.get(oid, f"obj_{oid:06d}")
        kp_text = ", ".join(f"k{i}: {float(v):.3f}" for i, v in enumerate(per_kp))
        eq = {"coupled": ", Eq. 6", "independent": ", Eq. 4"}.get(str(approx), "")
        self.loglik_label.value = (
            f"<div><b>log-likelihood</b> of the turned pose: <b>{total:.3f}</b> "
            f"({html.escape(approx_label(approx))}{eq}, unnormalised)</div>"
            f"<div>log density ln p(R | I) at its grid cell: {ll_pose:.3f} &nbsp; at the truth: "
            f"{ll_true:.3f} &nbsp; (uniform {UNIFORM_LL:.3f}, upper bound {upper_bound(recursion):.3f})</div>"
            f"<div style='font-size:85%'>per keypoint log p(k_i | I): {kp_text}</div>")
        self.heatmap_image.value = heat_png
        self.mollweide_image.value = moll_png
        self.error_html.value = ""
        self.state = {
            "object": name, "obj_id": oid, "index": idx, "approx": approx, "recursion": recursion,
            "R": R, "log_likelihood": total, "per_keypoint": per_kp.detach().clone(),
            "log_density": ll_pose, "log_density_true": ll_true, "seconds": time.perf_counter() - start,
        }
