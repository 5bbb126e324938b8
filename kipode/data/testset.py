"""Synthetic test sets: made from a seed, written once, cached outside the repository.

The evaluation protocol needs test images that no training run has seen. A test set is a BOP
dataset of kipode's procedural objects rendered from ``seed + TEST_SEED_OFFSET`` (training sets use
``seed + 10000``, validation ``seed + 20000``), so ``--seed 1`` never renders a training image.
Sets are cached in the user's cache folder (:func:`cache_root`): ``$KIPODE_CACHE`` when set, else
``$XDG_CACHE_HOME/kipode``, else ``~/.cache/kipode``; never inside the repository.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from kipode.data.bop import BopDataset
from kipode.data.synthetic import default_render_workers, write_dataset
from kipode.objects import OBJECT_NAMES, make_object

__all__ = ["synthetic_test_set", "cache_root", "cached_dataset", "object_names", "TEST_SEED_OFFSET"]


def cache_root() -> Path:
    """The folder of kipode's caches: ``$KIPODE_CACHE``, else ``$XDG_CACHE_HOME/kipode``, else
    ``~/.cache/kipode`` (the XDG base-directory convention)."""
    env = os.environ.get("KIPODE_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "kipode"


#: Added to the user's seed for synthetic *test* images, so that ``--seed 1`` never renders the
#: images of a training set written with seed 1 (the synthetic writer draws image ``g`` from
#: ``(seed, g)`` whatever the split).
TEST_SEED_OFFSET = 7_000_000


def synthetic_test_set(seed: int, images_per_object: int, *, objects: Sequence[str] | None = None,
                       cache_dir: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """A fresh synthetic BOP test set made from ``seed``, written once and reused.

    Images hold one to three objects; images are added (the writer resumes) until every
    object has ``images_per_object`` instances that pass the paper's filter (at most 95 %
    occluded). The images are drawn from ``seed + TEST_SEED_OFFSET``, never from a training
    seed. The set lives under ``cache_dir`` (default :func:`cache_root`) in a folder named by
    the seed, the size and the objects; it is written to a temporary folder and renamed when
    complete, so an interrupted run never leaves a set that looks complete.

    Args:
        seed: the test set's seed.
        images_per_object: instances wanted per object.
        objects: object names (default: all of :data:`kipode.objects.OBJECT_NAMES`).
        cache_dir: where the set goes.
        progress: show the writer's progress bar.

    Returns:
        The dataset's root folder (``BopDataset(root, split="test")`` reads it).
    """
    objects = object_names(objects)
    if isinstance(images_per_object, bool) or not isinstance(images_per_object, int) or images_per_object < 1:
        raise ValueError(f"images_per_object: must be a positive int, got {images_per_object!r}")
    base = Path(cache_dir) if cache_dir is not None else cache_root()
    root = base / f"synthetic-test-seed{int(seed)}-n{images_per_object}-{'-'.join(objects)}"
    return cached_dataset(root, lambda tmp: _write_synthetic(tmp, objects, images_per_object,
                                                             int(seed) + TEST_SEED_OFFSET, progress))


def object_names(objects: Sequence[str] | None) -> list[str]:
    """``objects`` as a list of kipode's object names (default: all of them); an unknown name is an error."""
    objects = list(OBJECT_NAMES if objects is None else objects)
    unknown = [o for o in objects if o not in OBJECT_NAMES]
    if unknown or not objects:
        raise ValueError(f"objects: unknown {unknown}; available names: {OBJECT_NAMES}")
    return objects


def cached_dataset(root: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """The dataset at ``root``, written by ``write(folder)`` unless a complete one is there.

    ``write`` fills a temporary folder beside ``root``; a ``.complete`` marker is added and the folder
    renamed to ``root`` only when it returns, so an interrupted run never leaves a set that looks
    complete (the next call starts again). Two processes that build the same set at once (the test
    workers of ``pytest -n 2``) both write it; the first rename wins and the other copy is dropped, so
    a complete set that another process may be reading is never replaced.

    Args:
        root: the dataset's folder.
        write: writes the whole dataset into the folder it is given.

    Returns:
        ``root`` as a ``Path``.
    """
    root = Path(root)
    if (root / ".complete").exists():
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=root.name + ".", dir=root.parent))
    try:
        write(tmp)
        (tmp / ".complete").write_text("ok\n")
        if root.exists() and not (root / ".complete").exists():
            shutil.rmtree(root, ignore_errors=True)  # an incomplete set left by an older version
        try:
            tmp.rename(root)
        except OSError:  # another process renamed its copy first
            if not (root / ".complete").exists():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def _write_synthetic(root: Path, objects: Sequence[str], images_per_object: int, seed: int,
                     progress: bool) -> None:
    """Write test images until each object has ``images_per_object`` kept instances."""
    models = [make_object(n) for n in objects]
    # One to three objects per image: about two in five images show a given object of five.
    n_images = math.ceil(1.3 * images_per_object * len(models) / 2.0) + 2
    for _ in range(12):
        write_dataset(root, models, split="test", n_images=n_images, seed=seed, progress=progress,
                      workers=default_render_workers())
        counts: dict[int, int] = {}
        for rec in BopDataset(root, split="test"):
            counts[rec.obj_id] = counts.get(rec.obj_id, 0) + 1
        short = [m.obj_id for m in models if counts.get(m.obj_id, 0) < images_per_object]
        if not short:
            return
        n_images = math.ceil(n_images * 1.4) + 2
    raise RuntimeError(f"synthetic test set: objects {short} still have fewer than {images_per_object} "
                       f"usable instances after {n_images} images")
