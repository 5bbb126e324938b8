"""Tests of kipode.data.testset: the cache folder and the synthetic test sets."""

from pathlib import Path

import pytest

from kipode.data.bop import BopDataset
from kipode.data.testset import TEST_SEED_OFFSET, cache_root, cached_dataset, object_names, synthetic_test_set
from kipode.objects import OBJECT_NAMES


def test_cache_root_follows_kipode_cache_then_xdg_then_home(monkeypatch, tmp_path):
    monkeypatch.setenv("KIPODE_CACHE", str(tmp_path / "mine"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "mine"
    monkeypatch.delenv("KIPODE_CACHE")
    assert cache_root() == tmp_path / "xdg" / "kipode"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "kipode"


def test_the_cache_is_never_inside_the_repository(monkeypatch):
    monkeypatch.delenv("KIPODE_CACHE", raising=False)
    repo = Path(__file__).resolve().parents[1]
    assert repo not in cache_root().resolve().parents


def test_synthetic_test_set_is_written_once_with_every_object(tmp_path):
    root = synthetic_test_set(5, 2, objects=["box", "clamp"], cache_dir=tmp_path, progress=False)
    assert root.parent == tmp_path and (root / ".complete").is_file()
    counts = {}
    for rec in BopDataset(root, split="test"):
        counts[rec.obj_id] = counts.get(rec.obj_id, 0) + 1
    assert set(counts) == {1, 2} and min(counts.values()) >= 2
    stamp = (root / "test").stat().st_mtime_ns
    assert synthetic_test_set(5, 2, objects=["box", "clamp"], cache_dir=tmp_path, progress=False) == root
    assert (root / "test").stat().st_mtime_ns == stamp  # reused, not rewritten
    assert [p for p in tmp_path.iterdir() if p != root] == []  # no temporary folder left behind
    assert TEST_SEED_OFFSET > 20_000  # never one of the training (10 000) or validation (20 000) offsets


def test_synthetic_test_set_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="objects: unknown"):
        synthetic_test_set(0, 2, objects=["teapot"], cache_dir=tmp_path)
    with pytest.raises(ValueError, match="images_per_object"):
        synthetic_test_set(0, 0, cache_dir=tmp_path)


def test_cached_dataset_writes_once_and_an_interrupted_write_leaves_nothing_complete(tmp_path):
    calls = []

    def fails(folder):
        (folder / "half.txt").write_text("x")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        cached_dataset(tmp_path / "set", fails)
    assert not (tmp_path / "set").exists() and list(tmp_path.iterdir()) == []

    def writes(folder):
        calls.append(folder)
        (folder / "data.txt").write_text("ok")

    root = cached_dataset(tmp_path / "set", writes)
    assert root == tmp_path / "set" and (root / "data.txt").read_text() == "ok"
    assert (root / ".complete").is_file()
    assert cached_dataset(tmp_path / "set", writes) == root and len(calls) == 1


def test_cached_dataset_keeps_the_set_another_process_completed_first(tmp_path):
    # The outer writer is overtaken: while it writes, "another process" (the nested call) completes the
    # same set. The outer copy must be dropped, not renamed over a set someone may be reading.
    def first(folder):
        (folder / "who.txt").write_text("first")

    def overtaken(folder):
        cached_dataset(tmp_path / "set", first)
        (folder / "who.txt").write_text("second")

    root = cached_dataset(tmp_path / "set", overtaken)
    assert (root / "who.txt").read_text() == "first" and (root / ".complete").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["set"]  # no temporary copy left behind


def test_object_names_defaults_to_all_and_names_an_unknown_one():
    assert object_names(None) == list(OBJECT_NAMES) and object_names(("box",)) == ["box"]
    with pytest.raises(ValueError, match=r"objects: unknown \['boxx'\]"):
        object_names(["boxx"])
