"""The batches of a training run: a seeded order per epoch, cut across processes, read by workers.

The scheme:

* Order: epoch ``e`` visits the crops in a permutation drawn from a generator seeded with
  ``seed * 1_000_003 + e`` (:class:`EpochSampler`); a run resumed at step ``k`` of an epoch starts
  at that permutation's batch ``k``, so it sees exactly the batches the uninterrupted run saw.
  Only full batches are taken (the last, partial one of an epoch is dropped).
* Processes: ``batch_size`` is the *global* batch, the crops of one optimisation step over all
  processes. Under ``torchrun`` with K processes, process ``r`` takes the ``r``-th of K equal
  slices of every global batch (``batch_size / K`` crops each), so the K slices together are the
  single process's batch, and the steps per epoch, the schedule and the order stay those of one
  process. ``batch_size`` must be a multiple of K.
* Randomness of an item: the sampler hands out ``(epoch, index)`` pairs and :class:`EpochItems`
  sets the dataset's epoch (``set_epoch``) before reading the item, so a dataset whose items are
  seeded by ``(seed, epoch, index)`` (:class:`kipode.data.crops.CropDataset`) gives the same crop,
  augmentation and target in this process, in any DataLoader worker, and after any resume.
* Workers (:func:`make_loader`): ``workers > 0`` reads the crops in that many worker processes,
  kept for the whole run (``persistent_workers``: each keeps its own decoded-image cache across
  epochs), with their own generator, so the main process's random state is not touched. With
  ``workers=0`` the main process reads them, exactly as before there were workers.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

__all__ = ["EpochSampler", "EpochItems", "collate", "make_loader"]


class EpochSampler(Sampler):
    """``(epoch, index)`` pairs of one epoch: a seeded permutation, one process's slice of each batch.

    Args:
        n: the number of crops.
        seed: the run's seed.
        batch_size: the global batch (over all processes).
        rank, world: this process and the number of processes (``batch_size % world == 0``).

    Example:
        >>> s = EpochSampler(10, seed=0, batch_size=4)
        >>> len(s)  # two full batches of 4; the last 2 crops are dropped
        8
        >>> a, b = (EpochSampler(10, 0, batch_size=4, rank=r, world=2).indices() for r in (0, 1))
        >>> s.indices()[:4] == a[:2] + b[:2]  # two processes' halves of batch 0 are its 4 crops
        True
    """

    def __init__(self, n: int, seed: int, *, batch_size: int, rank: int = 0, world: int = 1):
        if world < 1 or not 0 <= rank < world:
            raise ValueError(f"rank, world: need 0 <= rank < world, got {rank}, {world}")
        if batch_size < 1 or batch_size % world:
            raise ValueError(f"batch_size: {batch_size} must be a positive multiple of the {world} processes "
                             "(it is the global batch: the crops of one step over all processes)")
        self.n, self.seed, self.batch_size = int(n), int(seed), int(batch_size)
        self.rank, self.world = int(rank), int(world)
        self.epoch, self.start_step = 0, 0

    def set_epoch(self, epoch: int, start_step: int = 0) -> None:
        """Visit epoch ``epoch`` from its batch ``start_step`` on (resuming mid-epoch)."""
        self.epoch, self.start_step = int(epoch), int(start_step)

    def indices(self) -> list[int]:
        """This process's crop indices of the current epoch, in order."""
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        order = torch.randperm(self.n, generator=g)[self.start_step * self.batch_size:].tolist()
        per = self.batch_size // self.world
        out = []
        for b in range(len(order) // self.batch_size):  # full global batches only
            lo = b * self.batch_size + self.rank * per
            out.extend(order[lo:lo + per])
        return out

    def __iter__(self):
        return iter([(self.epoch, i) for i in self.indices()])

    def __len__(self) -> int:
        return max(0, (self.n - self.start_step * self.batch_size) // self.batch_size) * (
            self.batch_size // self.world)


class EpochItems(Dataset):
    """``dataset`` read by ``(epoch, index)`` keys: the epoch is set (``set_epoch``, when the dataset
    has it) before the item is read, in whichever process reads it."""

    def __init__(self, dataset: Dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, i = key
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        return self.dataset[i]


def collate(items: list[dict]) -> dict:
    """Stack a list of crop dicts into one batch dict: tensors and arrays stacked, numbers as a tensor,
    anything else as a list.

    Example:
        >>> b = collate([{"image": torch.zeros(3, 2, 2), "obj_id": 1},
        ...              {"image": torch.ones(3, 2, 2), "obj_id": 2}])
        >>> tuple(b["image"].shape), b["obj_id"].tolist()
        ((2, 3, 2, 2), [1, 2])
    """
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(vals[0], np.ndarray):
            out[k] = torch.from_numpy(np.stack(vals))
        elif isinstance(vals[0], (int, float, np.integer, np.floating)):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


def make_loader(dataset: Dataset, sampler: EpochSampler, *, workers: int = 0, pin_memory: bool = False,
                seed: int = 0) -> DataLoader:
    """The DataLoader of a run: ``sampler``'s slices of the global batches, collated, read by ``workers``
    worker processes (0: this process).

    Iterate it once per epoch after ``sampler.set_epoch(...)``; with workers, they live as long as the
    loader (each keeps its own copy of the dataset, and of its image cache).

    Args:
        dataset: crop dicts (``"image"``, ``"target"``, ``"obj_id"``, ...).
        sampler: the run's :class:`EpochSampler`.
        workers: worker processes.
        pin_memory: page-locked batches (faster copies to a GPU).
        seed: seeds the workers' generator (their own random state; kipode's items draw from their seeds).
    """
    per_process = sampler.batch_size // sampler.world
    extra = {}
    if workers > 0:
        # (No cv2.setNumThreads in the workers: in a process forked after OpenCV's pool ran, it hangs.)
        extra = dict(persistent_workers=True, generator=torch.Generator().manual_seed(int(seed)))
    return DataLoader(EpochItems(dataset), batch_size=per_process, sampler=sampler, drop_last=True,
                      num_workers=workers, collate_fn=collate, pin_memory=pin_memory, **extra)
