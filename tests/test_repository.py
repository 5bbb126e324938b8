"""The repository stays lean: no large files, small notebook outputs, only what a user needs.

Every committed version of a file stays in every clone forever, so these limits guard what
enters git, not just what is on disk:

- no git-tracked file over ``MAX_FILE_BYTES`` (25 MB; ``data/models/default.pt`` is about 18 MB);
- no notebook whose stored outputs are over ``MAX_OUTPUT_BYTES`` (400 kB), measured as the sum over
  its cells of ``len(json.dumps(cell["outputs"]))``: the outputs' compact JSON, without the file's
  indentation (a little below the bytes they take in the ``.ipynb``);
- no stray top-level folder ``11/`` (figures once written by no code) and nothing under
  ``data/models/`` but the shipped model and its records (the stage 1-7 records live in git
  history, see ``data/models/README.md``; ``default_stages.json`` is their compact join).

The git checks read ``git ls-files`` (the index) and skip, saying why, outside a git checkout.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MAX_FILE_BYTES = 25_000_000
MAX_OUTPUT_BYTES = 400_000
MODEL_FILES = {"README.md", "default.pt", "default_history.json", "default_loss_curve.png", "train.log",
               "default_stages.json",  # the eight stages' histories joined, downsampled (under 100 kB)
               "lmo.pt", "lmo_history.json", "lmo_loss_curve.png", "lmo_train.log",
               "ablation_targets.json",  # the target ablation of Sec. 3.2 (one-hot vs Gaussians), a few kB
               "ipdf.pt", "ipdf_history.json", "ipdf_loss_curve.png", "ipdf_train.log",  # the IPDF baseline
               # both methods' evaluate --json on the seed-13 test set, as data/models/README.md reports them
               "comparison/kipode_seed13.json", "comparison/ipdf_seed13.json",
               # default.pt's stage 1 (commit 7dcf01e) on the same crops: the equal-data row
               "comparison/kipode_equal_data_seed13.json",
               "comparison/lmo_real.json",  # lmo.pt on the 40 real LM-O images
               "reference_clock.json"}  # the compute ledger's seconds per training step
NOTEBOOKS = sorted(p for p in (REPO / "notebooks").rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts)


def tracked_files() -> list[str]:
    """The repository's git-tracked paths, relative to its root; skips outside a git checkout."""
    if shutil.which("git") is None:
        pytest.skip("git is not installed: cannot list the tracked files")
    try:
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=REPO, capture_output=True,
                             text=True, check=True, timeout=60).stdout.strip()
    except (subprocess.CalledProcessError, subprocess.TimeoutExpired) as err:
        pytest.skip(f"{REPO} is not a git checkout ({err})")
    if Path(top).resolve() != REPO:
        pytest.skip(f"{REPO} is not the root of a git checkout (the root is {top})")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True,
                         timeout=60).stdout
    return [p for p in out.decode("utf-8", "surrogateescape").split("\0") if p]


def output_bytes(notebook: Path) -> int:
    """The size of a notebook's stored outputs: ``len(json.dumps(cell["outputs"]))`` summed over cells."""
    cells = json.loads(notebook.read_text(encoding="utf-8"))["cells"]
    return sum(len(json.dumps(cell.get("outputs", []))) for cell in cells)


def test_no_tracked_file_is_over_25_mb():
    big = []
    for rel in tracked_files():
        path = REPO / rel
        if path.is_file() and not path.is_symlink():  # a tracked file deleted from the work tree: skip
            size = path.stat().st_size
            if size > MAX_FILE_BYTES:
                big.append(f"{rel}: {size / 1e6:.1f} MB")
    assert not big, f"git-tracked files over {MAX_FILE_BYTES / 1e6:.0f} MB: " + "; ".join(big)


def test_the_notebooks_are_found():
    assert len(NOTEBOOKS) >= 8, f"expected the lesson notebooks in {REPO / 'notebooks'}, found {NOTEBOOKS}"


@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_outputs_are_small(notebook):
    size = output_bytes(notebook)
    if size > MAX_OUTPUT_BYTES:
        cells = json.loads(notebook.read_text(encoding="utf-8"))["cells"]
        per_cell = sorted(((len(json.dumps(c.get("outputs", []))), i) for i, c in enumerate(cells)),
                          reverse=True)[:3]
        largest = ", ".join(f"cell {i}: {n / 1e3:.0f} kB" for n, i in per_cell)
        pytest.fail(f"{notebook.relative_to(REPO)}: outputs of {size / 1e3:.1f} kB, over the "
                    f"{MAX_OUTPUT_BYTES / 1e3:.0f} kB limit by {(size - MAX_OUTPUT_BYTES) / 1e3:.1f} kB "
                    f"(largest: {largest}); re-execute it with smaller figures (lower dpi)")


def test_no_stray_folder_11():
    assert not (REPO / "11").exists(), f"{REPO / '11'}: a stray folder (figures written by no code)"
    stray = [p for p in tracked_files() if p.startswith("11/")]
    assert not stray, f"tracked files under 11/: {stray}"


def test_data_models_holds_only_the_shipped_model():
    tracked = {p.removeprefix("data/models/") for p in tracked_files() if p.startswith("data/models/")}
    extra = sorted(tracked - MODEL_FILES)
    assert not extra, (f"data/models/ tracks files beyond the shipped model: {extra}; allowed: "
                       f"{sorted(MODEL_FILES)} (older records belong in git history, see its README)")
    missing = sorted({"README.md", "default.pt"} - tracked)
    assert not missing, f"data/models/ must track README.md and default.pt; missing: {missing}"


@pytest.mark.parametrize("name", ["default.pt", "lmo.pt", "ipdf.pt"])
def test_a_shipped_checkpoint_names_no_folder_of_the_machine_that_trained_it(name):
    from kipode.checkpoint import load_checkpoint

    meta = load_checkpoint(REPO / "data" / "models" / name)["meta"]
    absolute = {k: v for k, v in (meta.get("args") or {}).items() if isinstance(v, str) and v.startswith("/")}
    assert not absolute, f"data/models/{name}: its args name absolute paths {absolute}"
    budget = meta.get("budget")
    if budget is not None:  # issue 30's ledger: the whole budget, on the reference clock when known
        assert budget["run"]["steps"] > 0 and (budget["init"] is None or "/" not in budget["init"])
