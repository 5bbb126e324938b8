"""Several processes, one job: kipode under PyTorch's distributed engine (``torchrun``).

The scheme. One process is the default and stays exactly as it is without this module: no
process group, rank 0 of 1. Under ``torchrun --nproc_per_node=K -m kipode train|evaluate ...`` each
of the K processes finds its rank in the environment torchrun sets (``RANK``, ``WORLD_SIZE``,
``LOCAL_RANK``); :func:`setup` then joins the process group (``gloo`` on the CPU, ``nccl`` on
CUDA, where process ``LOCAL_RANK`` takes GPU ``LOCAL_RANK``). Across machines, torchrun's
``--nnodes`` / ``--rdzv-endpoint`` do the rest; the output folder must be shared by all of them.

Who does what:

* Training (:mod:`kipode.train`): every process holds the same network, wrapped in
  ``DistributedDataParallel`` (:func:`wrap`), and steps on its share of every global batch
  (:class:`kipode.data.loading.EpochSampler`); rank 0 alone logs, validates and writes checkpoints
  (:func:`is_main`), and :func:`barrier` makes the others wait where they read what it wrote.
* Evaluation (:func:`kipode.pipeline.run_evaluation`): the cases are cut into K contiguous blocks
  (:func:`shard`), each process scores its own block, and :func:`gather` brings them to rank 0.
* Data written once (a synthetic training or test set): rank 0 writes it while the others wait
  (:func:`main_first`).

Example (one process, no torchrun):
    >>> ctx = setup("cpu")
    >>> ctx.rank, ctx.world, ctx.main, ctx.active
    (0, 1, True, False)
    >>> shard(5, 0, 2), shard(5, 1, 2)
    (range(0, 2), range(2, 5))
"""

from __future__ import annotations

import contextlib
import datetime
import os
from collections.abc import Iterator
from dataclasses import dataclass

__all__ = ["Context", "setup", "context", "shutdown", "is_main", "barrier", "mean", "gather", "shard",
           "main_first", "local_device", "wrap", "TIMEOUT_MINUTES"]

#: How long a process waits for the others at a collective (rank 0 validating, writing a checkpoint).
TIMEOUT_MINUTES = 60


@dataclass(frozen=True)
class Context:
    """Where this process stands among the processes of one job.

    Attributes:
        rank: this process's index, 0 to ``world - 1`` (0 writes the files).
        world: the number of processes (1 without torchrun).
        local_rank: the index on this machine (the GPU it takes).
        active: a process group is joined (``world > 1``).
    """

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    active: bool = False

    @property
    def main(self) -> bool:
        """True on rank 0, the process that logs and writes."""
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value.strip() == "":
        return default
    try:
        return int(value)
    except ValueError as err:
        raise ValueError(f"{name}={value!r}: torchrun sets it to an integer") from err


def context() -> Context:
    """This process's :class:`Context`: from the joined process group, else from the environment."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return Context(dist.get_rank(), dist.get_world_size(), _env_int("LOCAL_RANK", 0), True)
    world = _env_int("WORLD_SIZE", 1)
    return Context(_env_int("RANK", 0) if world > 1 else 0, world, _env_int("LOCAL_RANK", 0), False)


def setup(device: str = "cpu") -> Context:
    """Join the process group when torchrun started several processes; a no-op otherwise.

    Idempotent: a second call returns the same context (the stages of a recipe share one group).

    Args:
        device: the device the job runs on (``"cpu"``, ``"cuda"``, ``"cuda:1"``): CUDA gets the
            ``nccl`` backend and this process's GPU ``LOCAL_RANK``, anything else ``gloo``.

    Returns:
        The :class:`Context`.

    Raises:
        ValueError: ``WORLD_SIZE`` says several processes but ``torch.distributed`` is missing.
    """
    import torch
    import torch.distributed as dist

    ctx = context()
    if ctx.world == 1 or ctx.active:
        return ctx
    if not dist.is_available():
        raise ValueError(f"WORLD_SIZE={ctx.world}, but this torch build has no torch.distributed")
    cuda = str(device).startswith("cuda")
    if cuda:
        torch.cuda.set_device(ctx.local_rank)
    dist.init_process_group("nccl" if cuda else "gloo",
                            timeout=datetime.timedelta(minutes=TIMEOUT_MINUTES))
    return context()


def shutdown() -> None:
    """Leave the process group (at the end of a command); a no-op without one."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_main() -> bool:
    """True on rank 0 (and in a single process)."""
    return context().main


def barrier() -> None:
    """Wait until every process gets here (a no-op in a single process)."""
    import torch.distributed as dist

    if context().active:
        dist.barrier()


def mean(value: float) -> float:
    """The mean of ``value`` over the processes (``value`` itself, untouched, in a single process).

    Every process must call it at the same point (a collective).
    """
    import torch
    import torch.distributed as dist

    ctx = context()
    if not ctx.active:
        return value
    t = torch.tensor([float(value)], dtype=torch.float64)
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t)
    return float(t.item()) / ctx.world


def gather(obj) -> list | None:
    """Every process's ``obj`` (any picklable object), in rank order, on rank 0; ``None`` on the others.

    In a single process: ``[obj]``.
    """
    import torch.distributed as dist

    ctx = context()
    if not ctx.active:
        return [obj]
    out = [None] * ctx.world if ctx.main else None
    dist.gather_object(obj, out, dst=0)
    return out


def shard(n: int, rank: int, world: int) -> range:
    """The block of ``range(n)`` that process ``rank`` of ``world`` takes: K contiguous blocks, in order,
    their sizes differing by at most one (so the blocks joined in rank order are ``range(n)``).

    Example:
        >>> [list(shard(5, r, 3)) for r in range(3)]
        [[0], [1, 2], [3, 4]]
    """
    if not 0 <= rank < world:
        raise ValueError(f"rank: must be in 0..{world - 1}, got {rank}")
    return range(rank * n // world, (rank + 1) * n // world)


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Run the block on rank 0 first, then on the others (data written once, read by all)."""
    ctx = context()
    if not ctx.main:
        barrier()
    try:
        yield
    finally:
        if ctx.main:
            barrier()


def local_device(device):
    """This process's device: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun; others unchanged.

    Args:
        device: a ``torch.device``.
    """
    import torch

    ctx = context()
    if ctx.world > 1 and device.type == "cuda" and device.index is None:
        return torch.device("cuda", ctx.local_rank)
    return device


def wrap(model, device):
    """``model`` in ``DistributedDataParallel`` when the process group is joined, else ``None``.

    The wrapper averages the gradients over the processes in ``backward``; the parameters are
    ``model``'s own (checkpoints save ``model``, never the wrapper). Batch-norm statistics stay per
    process (``SyncBatchNorm`` needs a GPU): each process normalises its own share of the batch.
    """
    import warnings

    from torch.nn.parallel import DistributedDataParallel

    if not context().active:
        return None
    # In the channels-last layout (the CPU's) a 1x1 kernel's gradient has other strides than its
    # weight over the same memory; DDP warns once about the copy that costs, harmlessly.
    warnings.filterwarnings("ignore", message="Grad strides do not match bucket view strides")
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids)
