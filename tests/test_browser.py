"""End-to-end: the pose explorer in JupyterLab, in headless Chromium, as a student sees it.

nbval proves the notebooks execute; this proves a student who runs ``make lab`` sees working
widgets. One JupyterLab server (from this interpreter, isolated in a tmp dir, see
tests/browser_utils.py) serves copies of the notebooks; Playwright drives Debian's chromium.

- ``test_pose_explorer_notebook`` opens NOTEBOOK (notebook 06), runs all cells from the Run menu,
  drags a rotation slider, switches coupled/independent and checks the log-likelihood changes,
  the heatmap and Mollweide images are non-blank and nothing shows an error.
- The ``test_harness_*`` tests run the same checks on a fake explorer (plain ipywidgets with the
  explorer's CSS classes, written to the tmp dir) with known values, and prove the checks FAIL
  when a callback raises (caught into the error area, or uncaught into the Log Console) and when
  JupyterLab runs without the widget extension.

Chromium that cannot start fails the tests (it is never a skip). Screenshots: build/browser/.
Set ``KIPODE_BROWSER_DISABLE_WIDGETS=1`` to run everything with the widget extension switched
off: then ``test_pose_explorer_notebook`` (and the harness tests) must fail.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests.browser_utils import (
    WIDGET_MANAGER,
    LabServer,
    NotebookPage,
    check_explorer,
    launch_chromium,
    strip_outputs,
)

REPO = Path(__file__).resolve().parents[1]
# The notebook under test: the one constant to change if it moves.
NOTEBOOK = REPO / "notebooks" / "06_pose_distributions.ipynb"
SHOTS = REPO / "build" / "browser"
DISABLE_WIDGETS = os.environ.get("KIPODE_BROWSER_DISABLE_WIDGETS", "").strip() not in ("", "0")

# The fake explorer: kipode's explorer contract (CSS classes) in plain ipywidgets, with a
# log-likelihood the test can recompute. FAIL breaks it on purpose for the harness's own tests.
FAKE_EXPLORER = r'''
import io

import ipywidgets as W
import numpy as np
from PIL import Image

FAIL = {fail!r}  # None; "caught": the callback's error goes to kipode-error; "uncaught": it escapes
WEIGHT = {weight!r}


def loglik(rx, ry, rz, approx):
    return 2.0 - WEIGHT[approx] * ((rx - 0.5) ** 2 + ry ** 2 + rz ** 2)


def png(rgb):
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, "PNG")
    return buf.getvalue()


def heatmaps(rx):
    v, u = np.mgrid[0:64, 0:256] / 64.0
    centres = (np.arange(4) + 0.5 + 0.3 * np.sin(rx + np.arange(4)), np.full(4, 0.5))
    heat = sum(np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / 0.02) for cu, cv in zip(*centres))
    return (np.stack([heat, 0.3 * heat, 1.0 - heat], -1).clip(0, 1) * 255).astype(np.uint8)


def mollweide(rx, ry):
    v, u = np.mgrid[-1:1:100j, -2:2:200j]
    inside = u ** 2 / 4 + v ** 2 <= 1
    dot = (u - rx / 1.6) ** 2 + (v - ry / 3.2) ** 2 < 0.02
    rgb = np.full((100, 200, 3), 255, np.uint8)
    rgb[inside] = (220, 220, 240)
    rgb[inside & dot] = (200, 30, 30)
    return rgb


sliders = [W.FloatSlider(min=-3.14, max=3.14, step=0.01, description=n) for n in ("rx", "ry", "rz")]
for s in sliders:
    s.add_class("kipode-" + s.description)
approx = W.ToggleButtons(options=["coupled", "independent", "tau"])
approx.add_class("kipode-approx")
label = W.HTML()
label.add_class("kipode-loglik")
heat, moll = W.Image(format="png"), W.Image(format="png")
heat.add_class("kipode-heatmaps")
moll.add_class("kipode-mollweide")
error = W.HTML()
error.add_class("kipode-error")


def update(change=None):
    rx, ry, rz = (s.value for s in sliders)
    if FAIL and change is not None:
        raise RuntimeError("fake explorer: this callback fails on purpose")
    label.value = f"<b>log-likelihood</b> ({{approx.value}}): {{loglik(rx, ry, rz, approx.value):.3f}}"
    heat.value, moll.value = png(heatmaps(rx)), png(mollweide(rx, ry))


def on_change(change):
    if FAIL == "uncaught":
        return update(change)
    try:
        update(change)
    except Exception as exc:
        error.value = f"<pre>{{type(exc).__name__}}: {{exc}}</pre>"


for w in (*sliders, approx):
    w.observe(on_change, "value")
update()
explorer = W.VBox([W.HBox(sliders), approx, label, W.HBox([heat, moll]), error])
explorer.add_class("kipode-explorer")
explorer
'''
FAKE_WEIGHT = {"coupled": 1.0, "independent": 16.0, "tau": 4.0}


def fake_loglik(rx: float, approx: str) -> float:
    """The fake explorer's log-likelihood at (rx, 0, 0), recomputed here."""
    return 2.0 - FAKE_WEIGHT[approx] * (rx - 0.5) ** 2


def write_fake_notebook(path: Path, fail: str | None = None) -> None:
    """Write the fake-explorer notebook (nbformat 4, kernelspec python3) to ``path``."""
    cells = [
        {"cell_type": "markdown", "id": "intro", "metadata": {},
         "source": "A fake explorer for the browser test's harness."},
        {"cell_type": "code", "id": "explorer", "metadata": {}, "execution_count": None, "outputs": [],
         "source": FAKE_EXPLORER.format(fail=fail, weight=FAKE_WEIGHT).strip()},
    ]
    notebook = {
        "cells": cells, "nbformat": 4, "nbformat_minor": 5,
        "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3 (ipykernel)",
                                    "language": "python"}},
    }
    path.write_text(json.dumps(notebook, indent=1))


def serve_root(root: Path) -> Path:
    """Fill a server root: a stripped copy of NOTEBOOK (if it exists) and the fake notebooks."""
    (root / "notebooks").mkdir(parents=True)
    if NOTEBOOK.exists():
        notebook = strip_outputs(json.loads(NOTEBOOK.read_text()))
        (root / "notebooks" / NOTEBOOK.name).write_text(json.dumps(notebook, indent=1))
    if (REPO / "data").is_dir():
        (root / "data").symlink_to(REPO / "data")  # notebooks that read ../data find it
    for fail in (None, "caught", "uncaught"):
        write_fake_notebook(root / f"fake_explorer_{fail or 'ok'}.ipynb", fail)
    return root


@pytest.fixture(scope="module")
def browser():
    """Headless Debian chromium through Playwright; a failure to start fails the tests."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as exc:
        pytest.fail(f"the browser test needs the playwright package in this environment: {exc}")
    playwright = sync_playwright().start()
    try:
        try:
            browser = launch_chromium(playwright)
        except RuntimeError as exc:
            pytest.fail(str(exc))
        yield browser
        browser.close()
    finally:
        playwright.stop()


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """Two JupyterLab servers, started together: ``main`` over copies of the notebooks, and
    ``no_widgets`` (the fake explorer only) with the widget extension switched off."""
    for old in [*SHOTS.glob("*.png"), *SHOTS.glob("*-result.json")]:
        old.unlink()  # this module's screenshots from an earlier run
    tmp = tmp_path_factory.mktemp("lab")
    plain = tmp / "no-widgets-root"
    plain.mkdir()
    write_fake_notebook(plain / "fake_explorer_ok.ipynb")
    disabled = [WIDGET_MANAGER] if DISABLE_WIDGETS else []
    main = LabServer(serve_root(tmp / "root"), tmp / "jupyter", disabled_extensions=disabled)
    no_widgets = LabServer(plain, tmp / "jupyter-no-widgets", disabled_extensions=[WIDGET_MANAGER])
    try:
        for server in (main, no_widgets):
            server.start(wait=False)
        for server in (main, no_widgets):
            server.wait()
        yield SimpleNamespace(main=main, no_widgets=no_widgets)
    finally:
        for server in (main, no_widgets):
            server.stop(wait=False)
        for server in (main, no_widgets):
            server.stop()


@pytest.fixture(scope="module")
def lab(servers):
    return servers.main


@pytest.fixture(scope="module")
def context(browser):
    """One browser context for the module, so JupyterLab's scripts load from its cache."""
    context = browser.new_context(viewport={"width": 1280, "height": 1000})
    yield context
    context.close()


@pytest.fixture
def open_notebook(context):
    """Open a notebook of a server in a new tab: ``open_notebook(server, path, label)``."""
    pages = []

    def _open(server: LabServer, path: str, label: str) -> NotebookPage:
        pages.append(context.new_page())
        nb = NotebookPage(pages[-1], server, SHOTS, label)
        nb.open(path)
        return nb

    yield _open
    for page in pages:
        page.close()


def _record(label: str, result: dict, t0: float) -> None:
    """Keep what the test saw beside its screenshots (build/browser/<label>-result.json)."""
    result = {**result, "wall_s": round(time.monotonic() - t0, 1)}
    (SHOTS / f"{label}-result.json").write_text(json.dumps(result, indent=1, default=str))


def test_pose_explorer_notebook(lab, open_notebook):
    assert NOTEBOOK.exists(), f"{NOTEBOOK.relative_to(REPO)} is missing: the explorer's notebook is tested"
    t0 = time.monotonic()
    nb = open_notebook(lab, f"notebooks/{NOTEBOOK.name}", "06")
    result = check_explorer(nb, run_timeout=90.0)
    _record("06", result, t0)


def test_harness_on_fake_explorer(lab, open_notebook):
    t0 = time.monotonic()
    nb = open_notebook(lab, "fake_explorer_ok.ipynb", "fake")
    result = check_explorer(nb)
    _record("fake", result, t0)
    # The labels read are the kernel's values: recompute them from the slider's readout.
    rx = float(result["readout"][1])
    start, moved, toggled = result["loglik"]
    assert result["approx"] == ("coupled", "independent")
    assert start == pytest.approx(fake_loglik(0.0, "coupled"), abs=1e-3)
    assert moved == pytest.approx(fake_loglik(rx, "coupled"), abs=1e-3)
    assert toggled == pytest.approx(fake_loglik(rx, "independent"), abs=1e-3)
    assert rx > 1.0  # 80 % of the track [-3.14, 3.14]: about 1.88


@pytest.mark.parametrize(
    ("fail", "shown"), [("caught", "error area"), ("uncaught", "Log Console")]
)
def test_harness_fails_when_callback_raises(lab, open_notebook, fail, shown):
    t0 = time.monotonic()
    nb = open_notebook(lab, f"fake_explorer_{fail}.ipynb", f"fake-raises-{fail}")
    expected = f"(?s)after dragging kipode-rx.*{shown}.*fails on purpose"
    with pytest.raises(AssertionError, match=expected) as exc:
        check_explorer(nb)
    _record(f"fake-raises-{fail}", {"failure": str(exc.value), "timings": nb.timings}, t0)


def test_harness_fails_without_widget_extension(servers, open_notebook):
    t0 = time.monotonic()
    nb = open_notebook(servers.no_widgets, "fake_explorer_ok.ipynb", "fake-no-widgets")
    with pytest.raises(AssertionError, match="plain-text repr.*did not load") as exc:
        check_explorer(nb)
    _record("fake-no-widgets", {"failure": str(exc.value), "timings": nb.timings}, t0)
