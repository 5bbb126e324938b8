"""Tests of kipode.data.loading: the seeded order, its slices across processes, and DataLoader workers
that change nothing (the same weights with 0 and 2 workers, and after a resume with workers)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from kipode.checkpoint import load_checkpoint
from kipode.config import quick_config
from kipode.data.loading import EpochItems, EpochSampler, collate, make_loader
from kipode.data.training_set import make_datasets
from kipode.model import KeypointUNet
from kipode.train import fit


def test_the_slices_of_k_processes_are_the_single_process_batches():
    n, batch = 23, 6
    for epoch, start in [(0, 0), (3, 0), (1, 2)]:
        one = EpochSampler(n, seed=5, batch_size=batch)
        one.set_epoch(epoch, start)
        single = one.indices()
        assert len(single) == len(one) == (n // batch - start) * batch  # full batches only
        for world in (2, 3):
            parts = []
            for rank in range(world):
                s = EpochSampler(n, seed=5, batch_size=batch, rank=rank, world=world)
                s.set_epoch(epoch, start)
                parts.append(s.indices())
                assert len(s) == len(parts[-1]) == len(single) // world
            per = batch // world
            for b in range(len(single) // batch):  # batch b of one process = the K slices of batch b
                joined = [i for p in parts for i in p[b * per:(b + 1) * per]]
                assert joined == single[b * batch:(b + 1) * batch], (epoch, start, world, b)
    # the order is the seed's and the epoch's; a resumed epoch starts at its batch
    a, b = EpochSampler(n, 5, batch_size=batch), EpochSampler(n, 5, batch_size=batch)
    b.set_epoch(0, 1)
    assert a.indices()[batch:] == b.indices()
    b.set_epoch(1)
    assert a.indices() != b.indices()
    assert [k for k in a] == [(0, i) for i in a.indices()]
    with pytest.raises(ValueError, match="multiple of the 4 processes"):
        EpochSampler(n, 0, batch_size=6, world=4)
    with pytest.raises(ValueError, match="rank, world"):
        EpochSampler(n, 0, batch_size=6, rank=2, world=2)


class _Recorder(torch.utils.data.Dataset):
    def __init__(self):
        self.epoch = None

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return 10

    def __getitem__(self, i):
        return {"x": torch.tensor([float(i)]), "epoch": self.epoch, "i": i}


def test_items_are_read_in_their_epoch_by_any_worker():
    sampler = EpochSampler(10, seed=1, batch_size=4)
    for workers in (0, 2):
        loader = make_loader(_Recorder(), sampler, workers=workers)
        for epoch in (0, 1, 2):
            sampler.set_epoch(epoch)
            batches = list(loader)
            assert len(batches) == 2 and all(b["epoch"].tolist() == [epoch] * 4 for b in batches)
            assert [i for b in batches for i in b["i"].tolist()] == sampler.indices()
    assert EpochItems(_Recorder())[(7, 3)]["epoch"] == 7
    b = collate([{"a": torch.zeros(2), "n": 1, "s": "x"}, {"a": torch.ones(2), "n": 2, "s": "y"}])
    assert b["a"].shape == (2, 2) and b["n"].tolist() == [1, 2] and b["s"] == ["x", "y"]


class PowerCut(Exception):
    pass


def _fit(config, data, *, log=None):
    train_set, val_items, keypoints, names = data
    torch.manual_seed(config.seed)
    model = KeypointUNet(sorted(keypoints), config.n_keypoints, width=config.width)
    fit(model, train_set, config, keypoints=keypoints, val_items=val_items, names=names,
        log=log or (lambda s: None))
    return model.state_dict()


def test_workers_give_the_same_weights_and_resume_exactly(tmp_path):
    base = quick_config(out=str(tmp_path / "w0"), epochs=2, images_per_object=8, checkpoint_minutes=0.0,
                        progress=False, plot=False)
    data = make_datasets(base, log=lambda s: None)  # crops with augmentations, seeded per (seed, epoch, item)
    assert len(data[0]) // base.batch_size >= 2  # at least two steps an epoch, so a resume lands mid-epoch
    plain = _fit(base, data)
    two = _fit(dataclasses.replace(base, out=str(tmp_path / "w2"), workers=2), data)
    assert all(torch.equal(plain[k], two[k]) for k in plain)

    cut = dataclasses.replace(base, out=str(tmp_path / "cut"), workers=2)

    def log(line):
        if line.startswith("step 3/"):
            raise PowerCut

    with pytest.raises(PowerCut):
        _fit(cut, data, log=log)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["training"]["step"] == 2
    resumed = _fit(dataclasses.replace(cut, resume=True), data)
    assert all(torch.equal(plain[k], resumed[k]) for k in plain)
