"""Tests of kipode.distributed and of kipode under torchrun: two CPU processes (gloo) train the quick
recipe and write one set of files; their first loss is exactly the mean of the two halves' losses,
and their first steps match one process with the same global batch; evaluation sharded over two
processes writes the JSON of one. The CUDA tests skip without a GPU (none has run them yet).

torchrun is started as ``python -m torch.distributed.run --standalone`` (a free port each time).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch

from kipode import distributed
from kipode._rng import seed_everything
from kipode.checkpoint import load_checkpoint
from kipode.cli import main
from kipode.config import TrainConfig
from kipode.data.loading import EpochSampler, collate
from kipode.data.training_set import make_datasets
from kipode.model import KeypointUNet, heatmap_loss
from kipode.recipes import load_recipe, run_recipe

CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (no GPU here; never run yet)")
#: How close two processes' losses come to one process's with the same global batch over the first
#: epoch of a stage (relative): batch-norm statistics are per process (each normalises its half of the
#: batch, 2 crops in the quick recipe), so the forward passes differ from the first step on and the
#: weights drift apart after it. Seen on this machine: 4e-3 at most in the first stage; 8e-3 at the
#: first step of the second, which starts from the first stage's already different weights.
FIRST_STAGE_REL, LATER_STAGE_REL = 1e-2, 5e-2


def _torchrun(args: list[str], cwd, nproc: int = 2, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", KIPODE_COMPILE="0", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", "kipode", *args]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=timeout)
    assert out.returncode == 0, (out.stdout[-4000:], out.stderr[-4000:])
    return out


def test_one_process_is_rank_0_of_1_and_collectives_are_identities():
    ctx = distributed.setup("cpu")
    assert (ctx.rank, ctx.world, ctx.main, ctx.active) == (0, 1, True, False)
    assert distributed.mean(1.25) == 1.25 and distributed.gather({"a": 1}) == [{"a": 1}]
    assert distributed.wrap(torch.nn.Linear(2, 2), torch.device("cpu")) is None
    distributed.barrier()
    with distributed.main_first():
        pass
    blocks = [distributed.shard(10, r, 4) for r in range(4)]
    assert [i for b in blocks for i in b] == list(range(10))
    assert max(map(len, blocks)) - min(map(len, blocks)) <= 1
    with pytest.raises(ValueError, match="rank"):
        distributed.shard(3, 2, 2)


def _history(folder):
    return json.loads((folder / "history.json").read_text())


def test_torchrun_trains_the_quick_recipe_on_two_processes(tmp_path):
    two, one = tmp_path / "two", tmp_path / "one"
    out = _torchrun(["train", "--recipe", "quick", "--out", str(two)], cwd=tmp_path)
    assert out.stdout.count("model: ") == 1  # rank 0 speaks for both
    assert main(["train", "--recipe", "quick", "--out", str(one)]) == 0

    # one set of files, written by rank 0 alone
    stages = [s.name for s in load_recipe("quick").stages]
    records = ["history.json", "recipe.toml", "synthetic", "train.log"]
    assert sorted(p.name for p in two.iterdir()) == sorted([*stages, *records])
    for s in stages:
        files = ["history.json", "last.pt", "model.pt", "stage.json", "synthetic"]
        assert sorted(p.name for p in (two / s).iterdir()) == files
    log = (two / "train.log").read_text()
    assert "on 2 processes" in log and log.count("done: ") == len(stages)
    assert log.count("step 1/") == len(stages)  # not once per process
    last = load_checkpoint(two / stages[-1] / "last.pt")
    assert last["training"]["step"] == _history(two / stages[-1])["step"]

    # Step 0, exactly: the same initial weights; each process normalises (batch norm) its half of
    # the global batch, and the logged loss is the mean over the processes.
    config = TrainConfig(**load_recipe("quick").stages[0].options, out=str(two / stages[0]))
    train_set, _, keypoints, _ = make_datasets(config, log=lambda s: None)  # the data rank 0 wrote
    seed_everything(config.seed)
    model = KeypointUNet(sorted(keypoints), config.n_keypoints, width=config.width).train()
    order = EpochSampler(len(train_set), config.seed, batch_size=config.batch_size).indices()
    first = order[:config.batch_size]
    batch = collate([train_set[i] for i in first])

    def loss(part: slice) -> float:
        with torch.no_grad():
            images = batch["image"][part].contiguous(memory_format=torch.channels_last)
            return float(heatmap_loss(model(images, batch["obj_id"][part]), batch["target"][part]))

    half = config.batch_size // 2
    whole, halves = loss(slice(None)), (loss(slice(0, half)) + loss(slice(half, None))) / 2
    h1, h2 = _history(one / stages[0])["train"], _history(two / stages[0])["train"]
    assert h1[0]["loss"] == pytest.approx(whole, rel=1e-6)  # one process: the whole batch
    assert h2[0]["loss"] == pytest.approx(halves, rel=1e-6)  # two: the mean of the halves
    assert abs(h2[0]["loss"] - halves) < abs(whole - halves) / 10  # the check tells the two apart
    # The first epoch's steps of every stage match one process's (the same schedule, step for step).
    for k, s in enumerate(stages):
        a, b = _history(one / s)["train"], _history(two / s)["train"]
        assert [(r["step"], r["lr"]) for r in a] == [(r["step"], r["lr"]) for r in b]
        n = round(1 / a[0]["epoch"])  # the steps of one epoch
        for ra, rb in zip(a[:n], b[:n]):
            rel = FIRST_STAGE_REL if k == 0 else LATER_STAGE_REL
            assert rb["loss"] == pytest.approx(ra["loss"], rel=rel), (s, ra["step"])
        assert all(math.isfinite(r["loss"]) for r in b)


def _tiny_bop(root, n_images=6):
    from kipode.data.synthetic import write_dataset
    from kipode.objects import make_object

    write_dataset(root, [make_object("box"), make_object("clamp")], split="test", n_images=n_images,
                  width=160, height=120, K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]],
                  size_px=(50.0, 70.0), objects_per_image=(2, 2), progress=False, seed=3)
    return root


def _numbers_close(a, b, path="") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), path
        for k in a:
            _numbers_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _numbers_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float):
        assert isinstance(b, float) and abs(a - b) <= 1e-6, (path, a, b)
    else:
        assert a == b, (path, a, b)


def test_torchrun_evaluate_shards_the_cases_and_writes_one_process_json(tmp_path):
    root = _tiny_bop(tmp_path / "bop")
    args = ["evaluate", "--dataset", str(root), "--oracle", "2", "--images-per-object", "3", "--recursion",
            "1", "--seed", "1", "--translation-steps", "3", "--approx", "coupled", "8", "calibrated",
            "--no-progress"]
    assert main([*args, "--json", str(tmp_path / "one.json")]) == 0
    out = _torchrun([*args, "--json", str(tmp_path / "two.json")], cwd=tmp_path)
    assert out.stdout.count("wrote ") == 1 and out.stdout.count("kipode evaluate: ") == 1
    one, two = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("one", "two"))
    assert (one.pop("processes"), two.pop("processes")) == (1, 2)
    one.pop("seconds"), two.pop("seconds")  # wall-clock times
    assert sum(o["n"] for o in one["objects"].values()) == 6  # 3 cases a process
    _numbers_close(one, two)


@CUDA
@pytest.mark.parametrize("precision", ["bf16", "fp16", "auto"])
def test_quick_recipe_trains_on_cuda(tmp_path, precision):
    result = run_recipe("quick", tmp_path / precision, overrides={"device": "cuda", "precision": precision},
                        log=lambda s: None)
    last = load_checkpoint(tmp_path / precision / load_recipe("quick").stages[-1].name / "last.pt")
    assert (last["training"]["scaler"] is not None) == (precision in ("fp16", "auto"))  # float16 needs it
    assert all(math.isfinite(v) for v in result["history"]["train"]["loss"])
    assert all(bool(torch.isfinite(v).all()) for v in last["state_dict"].values() if v.is_floating_point())


@CUDA
def test_the_likelihood_engine_runs_on_cuda_tensors():
    from kipode.distribution import refined_rotation_distribution, rotation_distribution
    from tests.helpers import K_CROP, T_OBJ, object_keypoints, pose_log_heatmaps

    kp = object_keypoints()
    R = torch.eye(3, dtype=torch.float64)
    h = pose_log_heatmaps(R, kp, 1.5).float()
    for fn, kw in [(rotation_distribution, dict(recursion=2)),
                   (refined_rotation_distribution, dict(recursion=3, coarse_recursion=2))]:
        cpu = fn(h, kp.float(), K_CROP.float(), T_OBJ.float(), translation_steps=5, **kw)
        gpu = fn(h.cuda(), kp.float().cuda(), K_CROP.float().cuda(), T_OBJ.float().cuda(),
                 translation_steps=5, **kw)
        assert gpu.mass.device.type == "cuda" and gpu.grid.device.type == "cuda"
        assert torch.allclose(gpu.log_density.cpu(), cpu.log_density, atol=1e-3), fn.__name__
        ll_gpu, ll_cpu = float(gpu.log_likelihood(R.float().cuda())), float(cpu.log_likelihood(R.float()))
        assert ll_gpu == pytest.approx(ll_cpu, abs=1e-3)


@pytest.mark.skipif(torch.cuda.device_count() < 2, reason="needs two GPUs")
def test_torchrun_trains_with_nccl_on_two_gpus(tmp_path):
    _torchrun(["train", "--recipe", "quick", "--out", str(tmp_path / "q"), "--device", "cuda"], cwd=tmp_path)
    assert (tmp_path / "q" / load_recipe("quick").stages[-1].name / "model.pt").is_file()
