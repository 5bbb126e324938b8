"""Drive JupyterLab in headless Chromium, as a student sees it, for tests/test_browser.py.

The scheme, in four pieces:

- ``LabServer`` starts ``python -m jupyter lab`` from this interpreter (so from the project's
  ``.venv``, with its lab extensions) on a free loopback port, token off, with every Jupyter
  config, data, runtime, settings and workspace directory inside a temporary folder: the user's
  own settings and running servers cannot leak in. Its settings switch off the news prompt and
  the update check (a closed network) and attach every notebook cell to the DOM. Kernels inherit
  the server's environment, with quick mode on (``KIPODE_QUICK=1`` unless already set). The
  server's log (which also holds the kernels' stderr) is kept for failure messages.
- ``launch_chromium`` starts Debian's chromium (``/usr/bin/chromium`` or ``$KIPODE_CHROMIUM``)
  through Playwright's ``executable_path``: no browser is ever downloaded. A browser that cannot
  start raises ``RuntimeError`` naming the command that installs it, so the test fails, not skips.
- ``NotebookPage`` is one browser tab on one notebook: it opens it, runs all cells from the Run
  menu, waits for the kernel, finds widgets by their CSS classes, drags a slider with the mouse,
  clicks toggle buttons, measures images from element screenshots, and collects what can show an
  error: the browser console, page errors, cell error outputs and the Log Console (where
  ipywidgets sends the traceback of a widget callback that raised).
- ``check_explorer`` runs a user's checks on a kipode explorer (the CSS-class contract of
  ``kipode.widgets.PoseExplorer``, below) and raises ``AssertionError`` saying what a student
  would have seen go wrong, saving screenshots of each step.

The explorer's contract: a VBox with class ``kipode-explorer``; FloatSliders ``kipode-rx``,
``kipode-ry``, ``kipode-rz``; ToggleButtons ``kipode-approx`` with options ``coupled``,
``independent``, ``tau``; an HTML label ``kipode-loglik`` whose text holds ``log-likelihood`` and
a number with 3 decimals; Image widgets (``<img>``) ``kipode-heatmaps`` and ``kipode-mollweide``;
an error area ``kipode-error`` that stays empty.
"""

from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from tests.helpers import free_port

__all__ = [
    "CHROMIUM_ARGS",
    "EXPLORER_CLASSES",
    "WIDGET_MANAGER",
    "LabServer",
    "NotebookPage",
    "check_explorer",
    "chromium_path",
    "image_stats",
    "launch_chromium",
    "parse_loglik",
    "strip_outputs",
]

# Chromium's flags for a closed network. Playwright adds its own fresh profile (and rejects
# --user-data-dir), --headless is repeated so the Debian wrapper sees it too.
CHROMIUM_ARGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)
# The JupyterLab extension that renders ipywidgets (from the jupyterlab_widgets package).
WIDGET_MANAGER = "@jupyter-widgets/jupyterlab-manager"
EXPLORER_CLASSES = {
    "explorer": "kipode-explorer",
    "sliders": ("kipode-rx", "kipode-ry", "kipode-rz"),
    "approx": "kipode-approx",
    "loglik": "kipode-loglik",
    "images": ("kipode-heatmaps", "kipode-mollweide"),
    "error": "kipode-error",
}
APPROX_OPTIONS = ("coupled", "independent", "tau")

# Browser-console text that means a widget failed (any level); console errors always count.
WIDGET_ERROR_RE = re.compile(
    r"Failed to load model class|Could not create (a )?(model|view)|Widget\b[^\n]{0,80}\bnot found"
    r"|model not found|Error displaying widget|Wrong widget protocol|Class \S+ not found",
    re.IGNORECASE,
)
# Browser errors that say nothing about the page's health (Chromium's layout-loop notice).
BENIGN_RE = re.compile(r"ResizeObserver loop")
# A cell's stderr output that is an exception (IPython's header line or a bare "XxxError: ...").
CELL_ERROR_RE = re.compile(
    r"Traceback \(most recent call last\)|^\s*([\w.]*(Error|Exception)|KeyboardInterrupt)\b", re.M
)
# An output that is a widget's plain-text repr: what shows when the widget extension is missing.
WIDGET_REPR_RE = re.compile(r"^\s*\w+\((children|value|description|layout|options)=", re.M)
LOGLIK_RE = re.compile(r"log-likelihood.*?([-+\u2212]?\d+\.\d{3})(?!\d)", re.IGNORECASE | re.DOTALL)

# JupyterLab user settings written into the temporary settings dir (JUPYTERLAB_SETTINGS_DIR).
LAB_SETTINGS = {
    # No "would you like to receive news?" prompt, no update check: the network is closed.
    "@jupyterlab/apputils-extension/notification": {"fetchNews": "false", "checkForUpdates": False},
    # Attach every cell to the DOM, so a widget far down a long notebook is there to find.
    "@jupyterlab/notebook-extension/tracker": {"windowingMode": "none"},
    "@jupyterlab/docmanager-extension/plugin": {"autosave": False},
}


def chromium_path() -> str:
    """The chromium binary the browser test drives: ``$KIPODE_CHROMIUM`` or ``/usr/bin/chromium``."""
    return os.environ.get("KIPODE_CHROMIUM", "/usr/bin/chromium")


def parse_loglik(text: str) -> float:
    """The number shown after "log-likelihood" in an explorer label (3 decimals).

    Args:
        text: the label's visible text.

    Returns:
        The number, as a float.

    Raises:
        AssertionError: the text holds no "log-likelihood" followed by a number with 3 decimals.

    Example:
        >>> parse_loglik("log-likelihood (coupled): -12.345 nats")
        -12.345
        >>> parse_loglik("mean log-likelihood = \u22120.500")
        -0.5
    """
    match = LOGLIK_RE.search(text)
    assert match, f"the kipode-loglik label {text!r} shows no 'log-likelihood' with a 3-decimal number"
    return float(match.group(1).replace("\u2212", "-"))


def image_stats(png: bytes) -> dict[str, float]:
    """How much a picture varies: its size, largest per-channel std and share of off-mode pixels.

    Args:
        png: an encoded image (a PNG screenshot of an element).

    Returns:
        ``{"width", "height", "std", "varied"}``: std of the pixel values (0-255, the largest over
        R, G, B) and the fraction of pixels whose colour differs from the commonest one. A blank
        picture has std 0 and varied 0.

    Example:
        >>> buf = io.BytesIO(); Image.new("RGB", (8, 4), "white").save(buf, "PNG")
        >>> image_stats(buf.getvalue())
        {'width': 8, 'height': 4, 'std': 0.0, 'varied': 0.0}
    """
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)  # (h, w, 3)
    flat = rgb.reshape(-1, 3)
    _, counts = np.unique(flat, axis=0, return_counts=True)
    return {
        "width": rgb.shape[1],
        "height": rgb.shape[0],
        "std": round(float(flat.std(axis=0).max()), 3),
        "varied": round(float(1.0 - counts.max() / len(flat)), 4),
    }


def strip_outputs(notebook: dict) -> dict:
    """A copy of a notebook (nbformat 4 dict) with no outputs, execution counts or widget state.

    The browser test runs its own copy from scratch: committed widget outputs whose state was
    stripped would otherwise show "model not found" before the run, which no student run hides.
    """
    nb = json.loads(json.dumps(notebook))
    nb.get("metadata", {}).pop("widgets", None)
    for cell in nb.get("cells", []):
        if cell.get("cell_type") == "code":
            cell["outputs"] = []
            cell["execution_count"] = None
    return nb


def launch_chromium(playwright):
    """Start headless chromium through Playwright, never downloading a browser.

    Args:
        playwright: the object ``sync_playwright().start()`` returns.

    Returns:
        A Playwright ``Browser``.

    Raises:
        RuntimeError: chromium is missing or fails to start; the message says how to install it.
    """
    exe = chromium_path()
    hint = (
        f"The browser test needs Debian's chromium at {exe}: run `make browser` (as root it installs "
        "it with apt-get), or `sudo apt-get install chromium`, or point KIPODE_CHROMIUM at a chromium."
    )
    if not Path(exe).is_file():
        raise RuntimeError(f"chromium not found at {exe}. {hint}")
    try:
        return playwright.chromium.launch(
            executable_path=exe, headless=True, args=list(CHROMIUM_ARGS), timeout=30_000
        )
    except Exception as exc:  # Playwright's own Error type: keep its message, add the hint.
        raise RuntimeError(f"chromium at {exe} failed to start: {exc}\n{hint}") from exc


class LabServer:
    """JupyterLab from this interpreter on a free loopback port, isolated in a temporary folder.

    Args:
        root: the folder served (the notebooks' copies live here).
        workdir: a folder for Jupyter's config, data, runtime, settings, workspaces and the log.
        disabled_extensions: lab extensions to switch off through ``labconfig/page_config.json``
            (e.g. ``[WIDGET_MANAGER]`` to show what a student without the widget extension sees).
        startup_timeout: seconds to wait for the server's REST API.

    Example (a context manager)::

        with LabServer(tmp / "root", tmp / "jupyter") as lab:
            page.goto(lab.url("lab"))
    """

    def __init__(self, root: Path, workdir: Path, *, disabled_extensions=(), startup_timeout=60.0):
        self.root = Path(root)
        self.workdir = Path(workdir)
        self.disabled_extensions = tuple(disabled_extensions)
        self.startup_timeout = startup_timeout
        self.port = free_port()
        self.log_path = self.workdir / "lab.log"
        self.proc: subprocess.Popen | None = None
        self._t0 = float("nan")
        self.startup_s = float("nan")

    def url(self, path: str = "") -> str:
        """The server's address for a path such as ``"lab/tree/x.ipynb"``."""
        return f"http://127.0.0.1:{self.port}/{path.lstrip('/')}"

    def log(self, tail: int = 6000) -> str:
        """The last ``tail`` characters of the server's (and its kernels') output."""
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return text[-tail:]

    def _environment(self) -> dict[str, str]:
        env = dict(os.environ)
        for var, sub in [
            ("JUPYTER_CONFIG_DIR", "config"), ("JUPYTER_DATA_DIR", "data"),
            ("JUPYTER_RUNTIME_DIR", "runtime"), ("JUPYTERLAB_SETTINGS_DIR", "settings"),
            ("JUPYTERLAB_WORKSPACES_DIR", "workspaces"), ("IPYTHONDIR", "ipython"),
        ]:
            (self.workdir / sub).mkdir(parents=True, exist_ok=True)
            env[var] = str(self.workdir / sub)
        env.pop("JUPYTER_CONFIG_PATH", None)
        env.pop("JUPYTER_PATH", None)
        env.setdefault("KIPODE_QUICK", "1")
        env["PYTHONUNBUFFERED"] = "1"
        for plugin, settings in LAB_SETTINGS.items():
            path = self.workdir / "settings" / f"{plugin}.jupyterlab-settings"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(settings))
        if self.disabled_extensions:
            path = self.workdir / "config" / "labconfig" / "page_config.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"disabledExtensions": {e: True for e in self.disabled_extensions}}))
        return env

    def start(self, wait: bool = True) -> LabServer:
        """Start the server and (unless ``wait=False``: then call ``wait()``) wait until it answers."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        cmd = [
            sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={self.port}",
            "--ServerApp.ip=127.0.0.1", "--ServerApp.port_retries=0", "--IdentityProvider.token=",
            f"--ServerApp.root_dir={self.root}", "--LabApp.news_url=",
            "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
        ]
        if os.geteuid() == 0:
            cmd.append("--allow-root")  # JupyterLab refuses to run as root without it (CI, here).
        self._t0 = time.monotonic()
        with self.log_path.open("w") as log:
            # Its own process group, so stop() can end the server together with its kernels.
            self.proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=self._environment(),
                cwd=self.root, start_new_session=True,
            )
        return self.wait() if wait else self

    def wait(self) -> LabServer:
        """Wait until the started server's REST API answers (``startup_timeout`` from its start)."""
        assert self.proc is not None, "call start() first"
        deadline = self._t0 + self.startup_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"JupyterLab exited with code {self.proc.returncode}:\n{self.log()}")
            try:
                with urllib.request.urlopen(self.url("api/status"), timeout=2) as resp:
                    if resp.status == 200:
                        self.startup_s = round(time.monotonic() - self._t0, 1)
                        return self
            except (urllib.error.URLError, ConnectionError, TimeoutError):
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"JupyterLab did not answer within {self.startup_timeout:.0f} s:\n{self.log()}")

    def stop(self, wait: bool = True) -> None:
        """Stop the server (SIGTERM: it shuts its kernels down), killing its group if it hangs.

        ``wait=False`` only sends the signal (to stop several servers at once); call again to wait.
        """
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        if not wait:
            return
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def __enter__(self) -> LabServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@dataclass
class Message:
    """One thing the browser reported: a console message or an uncaught page error."""

    kind: str  # console type ("error", "warning", "log", ...) or "pageerror"
    text: str

    def __str__(self) -> str:
        return f"[{self.kind}] {self.text}"


@dataclass
class NotebookPage:
    """One browser tab showing one notebook of a ``LabServer``.

    Args:
        page: a Playwright ``Page`` (a new tab; it is wired to collect console messages).
        server: the ``LabServer`` that serves the notebook.
        shots: folder for screenshots (created).
        label: prefix of the screenshot files, e.g. ``"06"``.
    """

    page: object
    server: LabServer
    shots: Path
    label: str
    messages: list[Message] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    kernel_sockets: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.shots = Path(self.shots)
        self.shots.mkdir(parents=True, exist_ok=True)
        self.page.on("console", lambda m: self.messages.append(Message(m.type, m.text)))
        self.page.on("pageerror", lambda e: self.messages.append(Message("pageerror", str(e))))
        # The notebook's execution indicator reads "idle" before any kernel is connected, so
        # readiness also waits for the page's websocket to a kernel.
        self.page.on(
            "websocket", lambda ws: "/api/kernels/" in ws.url and self.kernel_sockets.append(ws.url)
        )

    def kernel_idle(self) -> bool:
        """True when the page is connected to a kernel and both kernel indicators read idle."""
        status = self.page.locator(".jp-StatusBar-TextItem", has_text=re.compile(r"\| *Idle$"))
        return bool(
            self.kernel_sockets
            and self.page.locator('.jp-Notebook-ExecutionIndicator[data-status="idle"]').count()
            and status.count()
        )

    # --- opening and running -------------------------------------------------------------------

    def open(self, path: str, timeout: float = 60.0) -> None:
        """Open ``path`` (relative to the server root) in a fresh workspace; wait for an idle kernel.

        A kernel-selection dialog (a notebook without a known kernelspec) is accepted with its
        default kernel, as a student would.
        """
        t0 = time.monotonic()
        workspace = re.sub(r"\W", "-", self.label)
        self.page.goto(
            self.server.url(f"lab/workspaces/{workspace}/tree/{urllib.parse.quote(path)}?reset"),
            timeout=timeout * 1000,
        )
        deadline, idle_since = t0 + timeout, None
        while True:
            dialog = self.page.locator(".jp-Dialog")
            if dialog.count():
                self._answer_dialog(dialog.first)
                idle_since = None
            elif not self.kernel_idle():
                idle_since = None
            elif idle_since is None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since > 0.5:
                break
            if time.monotonic() > deadline:
                self.screenshot("failed-open")
                raise AssertionError(
                    f"{path}: the notebook's kernel was not idle {timeout:.0f} s after opening it.\n"
                    f"Browser: {self.messages_text()}\nServer log:\n{self.server.log()}"
                )
            self.page.wait_for_timeout(200)
        self.timings["open_s"] = round(time.monotonic() - t0, 1)

    def _answer_dialog(self, dialog) -> None:
        text = dialog.inner_text()
        if "kernel" in text.lower() and dialog.locator(".jp-mod-accept").count():
            dialog.locator(".jp-mod-accept").first.click()  # "Select" the default kernel
        else:
            raise AssertionError(f"JupyterLab showed an unexpected dialog: {text!r}")

    def menu(self, menu: str, item: str) -> None:
        """Click ``item`` in the menu bar's ``menu`` (e.g. ``"Run"``, ``"Run All Cells"``)."""
        self.page.locator(".lm-MenuBar-itemLabel", has_text=re.compile(f"^{re.escape(menu)}$")).click()
        self.page.locator(".lm-Menu-itemLabel", has_text=re.compile(f"^{re.escape(item)}$")).click()

    def run_all(self, timeout: float = 90.0) -> None:
        """Run → Run All Cells, then wait until no cell is queued or running and the kernel is idle.

        Raises:
            AssertionError: a cell raised (its traceback is in the message), or the run went on
                past ``timeout`` seconds.
        """
        t0 = time.monotonic()
        self.menu("Run", "Run All Cells")
        done = """() => {
            const prompts = [...document.querySelectorAll('.jp-Notebook .jp-CodeCell .jp-InputPrompt')]
                .map(p => p.textContent.trim());
            const status = document.querySelector('.jp-Notebook-ExecutionIndicator');
            return prompts.some(t => /\\[\\d+\\]/.test(t)) && !prompts.some(t => t.includes('*'))
                && status !== null && status.dataset.status === 'idle';
        }"""
        try:
            self.page.wait_for_function(done, timeout=timeout * 1000, polling=250)
        except Exception as exc:
            self.screenshot("failed-run")
            raise AssertionError(
                f"the notebook was still running {timeout:.0f} s after Run All Cells ({exc}).\n"
                f"Server log:\n{self.server.log()}"
            ) from None
        self.timings["run_all_s"] = round(time.monotonic() - t0, 1)
        errors = self.cell_errors()
        if errors:
            self.screenshot("failed-run")
            raise AssertionError("a cell raised when running the notebook:\n" + "\n\n".join(errors))

    def cell_errors(self) -> list[str]:
        """Each code cell that shows an exception, or was left unexecuted by Run All, described."""
        cells = self.page.evaluate("""() =>
            [...document.querySelectorAll('.jp-Notebook .jp-CodeCell')].map(c => ({
                prompt: (c.querySelector('.jp-InputPrompt') || {}).textContent || '',
                hidden: c.querySelector('.jp-InputPlaceholder') !== null,
                stderr: [...c.querySelectorAll(
                    '.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]')]
                    .map(o => o.innerText),
            }))""")
        raised = [
            f"code cell {i} {cell['prompt'].strip()} shows:\n{text[-3000:]}"
            for i, cell in enumerate(cells, start=1) for text in cell["stderr"] if CELL_ERROR_RE.search(text)
        ]
        # Run All stops at a cell that raised; without one, a cell left behind is an error itself.
        # A cell whose source is collapsed (the lessons' check cells) shows a placeholder and no
        # prompt: it is judged by its output alone (a raise there shows in its stderr above).
        return raised or [
            f"code cell {i} was not executed (prompt {cell['prompt'].strip()!r})"
            for i, cell in enumerate(cells, start=1)
            if not cell["hidden"] and not re.search(r"\[\d+\]", cell["prompt"])
        ]

    # --- widgets -------------------------------------------------------------------------------

    def widget(self, css_class: str):
        """The rendered widget(s) carrying ``css_class`` (a Playwright ``Locator``)."""
        return self.page.locator(f".jp-Notebook .{css_class}")

    def find_explorer(self, timeout: float = 30.0):
        """Wait for the rendered explorer (class ``kipode-explorer``) and return its locator.

        Raises:
            AssertionError: the output shows the widget's plain-text repr (the widget extension
                did not load) or nothing rendered in ``timeout`` seconds; the message says which
                lab extensions the page had and what the outputs show.
        """
        t0 = time.monotonic()
        explorer = self.widget(EXPLORER_CLASSES["explorer"])
        while time.monotonic() - t0 < timeout:
            if explorer.count():
                explorer.first.wait_for(state="visible", timeout=10_000)
                self.timings["explorer_s"] = round(time.monotonic() - t0, 1)
                return explorer.first
            outputs = self.page.locator(".jp-Notebook .jp-OutputArea-output")
            texts = outputs.all_inner_texts()
            reprs = [i for i, t in enumerate(texts) if WIDGET_REPR_RE.search(t)]
            broken = [i for i, t in enumerate(texts) if t.strip().startswith("Error displaying widget")]
            if reprs or broken or self.widget_errors():
                shown = outputs.nth((reprs or broken or [len(texts) - 1])[0])
                if texts:
                    shown.scroll_into_view_if_needed()
                self.screenshot("failed-no-widgets")
            if reprs:
                raise AssertionError(
                    "the explorer did not render: the output shows the widget's plain-text repr "
                    f"({texts[reprs[0]][:200]!r}), so the widget extension {WIDGET_MANAGER} did not load. "
                    + self.extension_report()
                )
            if broken or self.widget_errors():
                raise AssertionError(
                    f"the explorer did not render: {[texts[i][:200] for i in broken]!r}; browser console: "
                    + "; ".join(map(str, self.widget_errors())) + ". " + self.extension_report()
                )
            self.page.wait_for_timeout(250)
        self.screenshot("failed-no-explorer")
        raise AssertionError(
            f"no element with class {EXPLORER_CLASSES['explorer']!r} rendered {timeout:.0f} s after the "
            f"run. Outputs: {[t[:200] for t in self.output_texts()]!r}. {self.extension_report()}\n"
            f"Browser: {self.messages_text()}"
        )

    def output_texts(self) -> list[str]:
        """The visible text of every output in the notebook."""
        return self.page.locator(".jp-Notebook .jp-OutputArea-output").all_inner_texts()

    def extension_report(self) -> str:
        """Which lab extensions this page's config lists and which it disables."""
        config = self.page.evaluate(
            "() => JSON.parse((document.getElementById('jupyter-config-data') || {}).textContent || '{}')"
        )
        names = sorted(e.get("name", "?") for e in config.get("federated_extensions", []))
        disabled = sorted(config.get("disabledExtensions", {}) or [])
        return f"Lab extensions on the page: {names}; disabled: {disabled}."

    def drag_slider(self, css_class: str, fraction: float) -> tuple[str, str]:
        """Drag a FloatSlider's handle with the mouse to ``fraction`` (0-1) of its track.

        Returns:
            The slider's readout text before and after.
        """
        slider = self.widget(css_class).first
        handle = slider.locator(".noUi-handle").first
        handle.scroll_into_view_if_needed()
        before = slider.locator(".widget-readout").inner_text()
        box, track = handle.bounding_box(), slider.locator(".noUi-base").first.bounding_box()
        x0, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        x1 = track["x"] + fraction * track["width"]
        mouse = self.page.mouse
        mouse.move(x0, y)
        mouse.down()
        for step in range(1, 11):
            mouse.move(x0 + (x1 - x0) * step / 10, y)
            self.page.wait_for_timeout(20)
        mouse.up()
        return before, slider.locator(".widget-readout").inner_text()

    def click_toggle(self, css_class: str, option: str) -> None:
        """Click the button labelled ``option`` of a ToggleButtons widget and check it is selected."""
        button = self.widget(css_class).first.locator(
            "button.widget-toggle-button", has_text=re.compile(f"^{re.escape(option)}$")
        )
        button.click()
        self.page.wait_for_function(
            "b => b.classList.contains('mod-active')", arg=button.element_handle(), timeout=5000
        )

    def text(self, css_class: str) -> str:
        """The visible text of the first widget carrying ``css_class``."""
        return self.widget(css_class).first.inner_text().strip()

    def image(self, css_class: str, name: str) -> dict[str, float]:
        """Check the widget is a loaded ``<img>``; screenshot it as ``name`` and measure it."""
        img = self.widget(css_class).first
        tag = img.evaluate("e => e.tagName")
        assert tag == "IMG", f"the {css_class} widget renders as <{tag.lower()}>, not <img>"
        img.scroll_into_view_if_needed()
        self.page.wait_for_function(
            "e => e.complete && e.naturalWidth > 0", arg=img.element_handle(), timeout=10_000
        )
        return image_stats(img.screenshot(path=self.shots / f"{self.label}-{name}.png"))

    # --- what can show an error ----------------------------------------------------------------

    def log_console_count(self) -> int:
        """Entries the JupyterLab Log Console holds for this notebook (its status-bar item)."""
        titles = self.page.locator(".jp-LogConsoleStatusItem [title]").evaluate_all(
            "els => els.map(e => e.getAttribute('title'))"
        )
        counts = [int(m.group(1)) for t in titles if (m := re.search(r"(\d+) log entr", t or ""))]
        return max(counts, default=0)

    def log_console_errors(self) -> list[str]:
        """The Log Console's error entries (e.g. a widget callback's traceback), opening it."""
        if not self.log_console_count():
            return []
        if not self.page.locator(".jp-LogConsolePanel").count():
            self.menu("View", "Show Log Console")
            self.page.locator(".jp-LogConsolePanel").wait_for(timeout=5000)
            self.page.wait_for_timeout(300)
        return self.page.evaluate("""() =>
            [...document.querySelectorAll('.jp-LogConsolePanel .jp-OutputArea-child')]
                .filter(c => {
                    const p = c.querySelector('[data-log-level]');
                    return p && ['error', 'critical'].includes(p.dataset.logLevel);
                })
                .map(c => c.innerText)""")

    def widget_errors(self) -> list[Message]:
        """Browser messages that show a widget (or the page) failing."""
        return [
            m for m in self.messages
            if (m.kind in ("error", "pageerror") or WIDGET_ERROR_RE.search(m.text))
            and not BENIGN_RE.search(m.text)
        ]

    def messages_text(self, limit: int = 20) -> str:
        return "; ".join(str(m) for m in self.messages[-limit:]) or "(no console messages)"

    def screenshot(self, name: str) -> Path:
        """Save a screenshot of the whole tab as ``<shots>/<label>-<name>.png``."""
        path = self.shots / f"{self.label}-{name}.png"
        self.page.screenshot(path=path)
        return path


def _settle(nb: NotebookPage, old_label: str, log_before: int, timeout: float) -> str:
    """Wait for the label to change and the kernel to go idle, or for an error to show.

    Returns the label's text once it has been stable (and the kernel idle) for half a second,
    or when the error area fills or the Log Console gets a new entry (it held ``log_before``),
    or at ``timeout``.
    """
    deadline = time.monotonic() + timeout
    last, stable_since = None, time.monotonic()
    while time.monotonic() < deadline:
        label = nb.text(EXPLORER_CLASSES["loglik"])
        if nb.text(EXPLORER_CLASSES["error"]) or nb.log_console_count() > log_before:
            return label
        idle = nb.kernel_idle()
        if label != last:
            last, stable_since = label, time.monotonic()
        elif label != old_label and idle and time.monotonic() - stable_since > 0.5:
            return label
        nb.page.wait_for_timeout(100)
    return nb.text(EXPLORER_CLASSES["loglik"])


def _assert_no_errors(nb: NotebookPage, after: str) -> None:
    """Fail if the error area, the Log Console or the browser console shows an error."""
    shown = nb.text(EXPLORER_CLASSES["error"])
    assert not shown, f"after {after}, the explorer's error area (kipode-error) shows:\n{shown}"
    logged = nb.log_console_errors()
    assert not logged, (
        f"after {after}, the Log Console shows {len(logged)} error(s); the last ends:\n{logged[-1][-1500:]}"
    )
    bad = nb.widget_errors()
    assert not bad, f"after {after}, the browser console shows widget errors: " + "; ".join(map(str, bad))


def check_explorer(nb: NotebookPage, *, run_timeout: float = 90.0, react_timeout: float = 20.0) -> dict:
    """Run the open notebook and check its explorer as a student would use it.

    Runs all cells, finds the explorer and its parts by CSS class, checks the images are loaded
    and non-blank, drags the ``kipode-rx`` slider to 80 % of its track and switches the
    approximation, and asserts that each move changes the shown log-likelihood while no error
    shows (error area, Log Console, browser console). Screenshots go to ``nb.shots``.

    Args:
        nb: a ``NotebookPage`` with the notebook already open.
        run_timeout: seconds Run All Cells may take.
        react_timeout: seconds one interaction may take to update the label.

    Returns:
        What was seen: ``{"loglik": [start, after slider, after toggle], "readout": (before,
        after), "approx": (from, to), "images": {class: stats}, "timings": {...}}``.

    Raises:
        AssertionError: naming the first thing that went wrong.
    """
    try:
        return _check_explorer(nb, run_timeout, react_timeout)
    except Exception:
        try:
            nb.screenshot("failed")
        except Exception:  # the page itself may be gone; the original error matters more
            pass
        raise


def _check_images(nb: NotebookPage, step: str) -> dict[str, dict[str, float]]:
    """Screenshot and measure the explorer's images; fail if one is tiny or blank."""
    images = {}
    for name in EXPLORER_CLASSES["images"]:
        stats = nb.image(name, f"{step}-{name.removeprefix('kipode-')}")
        assert stats["width"] >= 16 and stats["height"] >= 16, f"{name} is tiny ({step}): {stats}"
        assert stats["std"] > 2.0 and stats["varied"] > 0.01, f"{name} looks blank ({step}): {stats}"
        images[f"{name}-{step}"] = stats
    return images


def _check_explorer(nb: NotebookPage, run_timeout: float, react_timeout: float) -> dict:
    c = EXPLORER_CLASSES
    nb.run_all(timeout=run_timeout)
    explorer = nb.find_explorer()

    # The contract's parts, once each.
    for name in (*c["sliders"], c["approx"], c["loglik"], *c["images"], c["error"]):
        found = explorer.locator(f".{name}").count()
        assert found == 1, f"the explorer has {found} elements with class {name!r}, expected 1"
    for name in c["sliders"]:
        classes = explorer.locator(f".{name}").get_attribute("class").split()
        assert {"widget-slider", "widget-hslider"} <= set(classes), f"{name} is not a slider: {classes}"
    approx = explorer.locator(f".{c['approx']}")
    options = approx.locator("button.widget-toggle-button").all_inner_texts()
    assert tuple(o.strip() for o in options) == APPROX_OPTIONS, f"kipode-approx options: {options}"
    active = approx.locator("button.mod-active").inner_text().strip()
    start_label = nb.text(c["loglik"])
    parse_loglik(start_label)
    nb.page.wait_for_timeout(300)  # let the images paint before the screenshots
    explorer.screenshot(path=nb.shots / f"{nb.label}-1-explorer.png")
    nb.screenshot("1-page")
    _assert_no_errors(nb, "running the notebook")
    images = _check_images(nb, "start")

    # Move a rotation slider with the mouse.
    logged = nb.log_console_count()
    readout = nb.drag_slider(c["sliders"][0], 0.8)
    assert readout[0] != readout[1], f"dragging kipode-rx did not move it (readout {readout})"
    moved_label = _settle(nb, start_label, logged, react_timeout)
    _assert_no_errors(nb, f"dragging kipode-rx from {readout[0]} to {readout[1]}")

    # Switch the approximation (coupled <-> independent).
    target = "independent" if active != "independent" else "coupled"
    logged = nb.log_console_count()
    nb.click_toggle(c["approx"], target)
    toggled_label = _settle(nb, moved_label, logged, react_timeout)
    _assert_no_errors(nb, f"switching kipode-approx from {active} to {target}")
    nb.page.wait_for_timeout(300)
    explorer.screenshot(path=nb.shots / f"{nb.label}-2-explorer-moved.png")
    nb.screenshot("2-page-moved")
    images |= _check_images(nb, "moved")

    values = [parse_loglik(t) for t in (start_label, moved_label, toggled_label)]
    assert values[1] != values[0], (
        f"dragging kipode-rx ({readout[0]} -> {readout[1]}) did not change the log-likelihood: "
        f"{start_label!r} -> {moved_label!r}"
    )
    assert values[2] != values[1], (
        f"switching kipode-approx {active} -> {target} did not change the log-likelihood: "
        f"{moved_label!r} -> {toggled_label!r}"
    )
    _assert_no_errors(nb, "the checks")
    return {
        "loglik": values, "labels": [start_label, moved_label, toggled_label], "readout": readout,
        "approx": (active, target), "images": images, "timings": dict(nb.timings),
    }
