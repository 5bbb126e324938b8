"""Tests of kipode.recipes and ``python -m kipode train --recipe``: the format, its errors, the shipped
recipes, and a run killed twice that ends with the uninterrupted run's weights."""

from __future__ import annotations

import json

import pytest
import torch

from kipode.checkpoint import load_checkpoint
from kipode.cli import main
from kipode.recipes import RECIPES_DIR, load_recipe, recipe_path, run_recipe


class PowerCut(Exception):
    """The simulated interruption."""


def _cut_at(stage: str, step: int, lines: list):
    """A log that records every line and cuts the power when ``stage`` logs its step ``step``."""
    current = [None]

    def log(line: str) -> None:
        lines.append(line)
        if line.startswith("stage "):
            current[0] = line.split()[1]
        if current[0] == stage and line.startswith(f"step {step}/"):
            raise PowerCut(f"stage {stage}, step {step}")

    return log


def _weights(path):
    return load_checkpoint(path)["state_dict"]


def test_quick_recipe_killed_twice_ends_with_the_uninterrupted_weights(tmp_path, capsys):
    straight = tmp_path / "straight"
    assert main(["train", "--recipe", "quick", "--out", str(straight)]) == 0
    assert f"model: {straight / 'b' / 'model.pt'}" in capsys.readouterr().out

    cut = tmp_path / "cut"
    lines: list[str] = []
    with pytest.raises(PowerCut):  # mid-epoch in stage a (its last.pt is of step 4)
        run_recipe("quick", cut, log=_cut_at("a", 5, lines))
    with pytest.raises(PowerCut):  # stage a resumes and ends; stage b is cut at its step 2
        run_recipe("quick", cut, log=_cut_at("b", 2, lines))
    result = run_recipe("quick", cut, log=lines.append)
    assert result["stages"] == ["a", "b"] and result["model"] == str(cut / "b" / "model.pt")

    # the same weights, bit for bit, and the same losses, as the run that was never interrupted
    a, b = _weights(straight / "b" / "model.pt"), _weights(cut / "b" / "model.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for stage in ("a", "b"):
        ha, hb = (json.loads((d / stage / "history.json").read_text()) for d in (straight, cut))
        assert [r["loss"] for r in ha["train"]] == [r["loss"] for r in hb["train"]], stage
    # each restart said what it did, and the one log holds all three runs
    assert any(line.startswith(f"resumed from {cut / 'a' / 'last.pt'} at step 4") for line in lines)
    assert any(line.startswith(f"resumed from {cut / 'b' / 'last.pt'} at step 1") for line in lines)
    assert any(line.startswith("stage a (1/2): done") and "skipped" in line for line in lines)
    log = (cut / "train.log").read_text()
    assert log.count("recipe quick (") == 3 and log.count("done: 6 steps") == 2
    # one history across the stages: cumulative steps, stage b's after stage a's
    joined = json.loads((cut / "history.json").read_text())
    assert [s["name"] for s in joined["stages"]] == ["a", "b"]
    assert joined["train"]["step"] == list(range(1, 13)) and joined["train"]["stage"] == [1] * 6 + [2] * 6
    assert json.loads((cut / "b" / "stage.json").read_text())["done"] is True
    # stage b started from stage a's weights and trained with its own targets
    meta_b = load_checkpoint(cut / "b" / "model.pt")["meta"]
    assert meta_b["args"]["init"] == str(cut / "a" / "model.pt") and meta_b["sigma"] == 0.5
    # the stages shared one data folder
    assert (cut / "a" / "synthetic").is_symlink() and (cut / "b" / "synthetic").resolve() == (
        cut / "synthetic").resolve()
    # a finished recipe run again does nothing but say so
    again: list[str] = []
    run_recipe("quick", cut, log=again.append)
    assert sum("skipped" in line for line in again) == 2
    assert not any(line.startswith("step ") for line in again)


def test_recipe_command_line_refuses_what_the_recipe_sets(tmp_path, capsys):
    out = ["--out", str(tmp_path / "r")]
    for argv, message in [(["--lr", "1e-3"], "--lr: set by the recipe"),
                          (["--no-augment"], "--no-augment: set by the recipe"),
                          (["--quick"], "--quick, --recipe: give one of them"),
                          (["--epochs", "10"], "--epochs: set by the recipe")]:  # the default, still given
        assert main(["train", "--recipe", "quick", *out, *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert main(["train", "--recipe", "quick"]) == 2
    assert "--recipe: needs --out DIR" in capsys.readouterr().err
    assert main(["train", "--recipe", "no-such-recipe", *out]) == 2
    err = capsys.readouterr().err
    assert "no-such-recipe" in err and all(name in err for name in ("default", "lmo", "quick"))
    assert not (tmp_path / "r").exists()  # nothing ran


def _write(tmp_path, text: str):
    path = tmp_path / "r.toml"
    path.write_text(text)
    return path


def test_recipe_format_and_its_errors(tmp_path):
    ok = _write(tmp_path, """
[defaults]
width = 0.25
method = "kipode"   # any TrainConfig field, the IPDF baseline's included
augment = false

[[stage]]
name = "first"
epochs = 3

[[stage]]
name = "again"
init = "first"
repeat = 3
lr = 1e-4
""")
    r = load_recipe(ok)
    assert r.name == "r" and [s.name for s in r.stages] == ["first", "again-1", "again-2", "again-3"]
    assert [s.options.get("init") for s in r.stages] == [None, "first", "again-1", "again-2"]
    assert all(s.options["width"] == 0.25 and s.options["augment"] is False for s in r.stages)
    assert [s.group for s in r.stages] == ["first", "again", "again", "again"]
    assert recipe_path("quick") == RECIPES_DIR / "quick.toml"
    bad = [
        ("[[stage]]\nname = 'a'\nlrr = 1\n", "unknown key 'lrr'; the keys are TrainConfig's fields"),
        ("[[stage]]\nname = 'a'\nout = 'x'\n", "'out' is set by the runner"),
        ("[[stage]]\nname = 'a'\ninit = 'b'\n[[stage]]\nname = 'b'\n", "init = 'b' names no earlier stage"),
        ("[[stage]]\nname = 'a'\n[[stage]]\nname = 'a'\n", "the stage name 'a' is used twice"),
        ("[[stage]]\nname = 'a'\ncrop_size = 40\n", "[[stage]] a: crop_size: must be a multiple of 32"),
        ("[[stage]]\nname = 'a'\nimages_per_object = 10\n[[stage]]\nname = 'b'\nimages_per_object = 5\n",
         "images_per_object 5 is below stage a's 10"),
        ("[[stage]]\nname = 'a'\n[[stage]]\nname = 'b'\nseed = 1\n", "differs in ['seed']"),
        ("[[stage]]\nname = 'a b'\n", "needs a name of letters"),
        ("[stages]\n", "unknown top-level keys ['stages']"),
        ("[recipe]\n", "needs at least one [[stage]]"),
        ("[[stage]\n", "not valid TOML"),
    ]
    for text, message in bad:
        with pytest.raises(ValueError) as err:
            load_recipe(_write(tmp_path, text))
        assert message in str(err.value) and "r.toml" in str(err.value), text
    with pytest.raises(FileNotFoundError, match="the recipes in"):
        load_recipe("nope")
    with pytest.raises(ValueError, match=r"overrides: \['lr'\] are set by the recipe"):
        run_recipe(r, tmp_path / "out", overrides={"lr": 1.0})


def test_a_stage_started_with_other_settings_is_refused(tmp_path):
    first = _write(tmp_path, "[[stage]]\nname = 'a'\nepochs = 1\n")
    (tmp_path / "out" / "a").mkdir(parents=True)
    (tmp_path / "out" / "a" / "stage.json").write_text(json.dumps({"name": "a", "done": True,
                                                                    "options": {"epochs": 2}}))
    with pytest.raises(ValueError, match=r"started with other settings \(differing: \['epochs'\]\)"):
        run_recipe(first, tmp_path / "out", log=lambda s: None)


def test_the_shipped_recipes_are_the_recorded_procedures():
    default = load_recipe("default")
    names = [s.name for s in default.stages]
    assert names == [f"stage{i}" for i in range(1, 8)] + [f"stage8-{j}" for j in range(1, 11)]
    o = {s.name: s.options for s in default.stages}
    # data/models/README.md's table: images per object, epochs (max steps), peak lr, sigma, start
    table = {"stage1": (1000, 64, None, 2e-3, 1.0, None),
             "stage2": (4800, 8, None, 1e-3, 1.0, "stage1"),
             "stage3": (7200, 8, None, 5e-4, 1.0, "stage2"),
             "stage4": (12000, 6, None, 4e-4, 1.0, "stage3"),
             "stage5": (19200, 3, None, 3e-4, 1.0, "stage4"),
             "stage6": (19200, 4, 10500, 2e-4, 1.0, "stage5"),
             "stage7": (19200, 4, 9000, 2e-4, 0.25, "stage6"),
             "stage8-1": (19200, 1, 400, 2e-4, 0.25, "stage7"),
             "stage8-10": (19200, 1, 400, 2e-4, 0.25, "stage8-9")}
    for name, (ipo, epochs, max_steps, lr, sigma, init) in table.items():
        got = (o[name]["images_per_object"], o[name]["epochs"], o[name].get("max_steps"), o[name]["lr"],
               o[name].get("sigma", 1.0), o[name].get("init"))
        assert got == (ipo, epochs, max_steps, lr, sigma, init), name
    for opts in o.values():
        assert (opts["batch_size"], opts["crop_size"], opts["width"], opts["seed"], opts["precision"],
                opts["val_images_per_object"], opts["val_recursion"]) == (32, 64, 0.5, 0, "bf16", 6, 2)
    lmo = load_recipe("lmo")
    assert [s.name for s in lmo.stages] == ["lmo2", "lmo3", "lmo4"]
    assert [r["split"] for r in lmo.renders] == ["train", "val"]
    s, s3, s4 = (st.options for st in lmo.stages)
    assert (s["epochs"], s["lr"], s["precision"], s["init_backbone"], s["cutout"]) == (
        2, 2e-3, "bf16", "{repo}/data/models/default.pt", 0.5)
    # lmo3 continues from lmo2 on the same renders: one more epoch at a quarter of lmo2's peak rate
    assert (s3["init"], s3["dataset"], s3["epochs"], s3["lr"], s3["cutout"]) == (
        "lmo2", s["dataset"], 1, 5e-4, 0.5)
    # lmo4 continues from lmo3 for 6 500 steps at half lmo2's peak rate, its cosine over those steps
    assert (s4["init"], s4["dataset"], s4["max_steps"], s4["lr"], s4["cutout"]) == (
        "lmo3", s["dataset"], 6500, 1e-3, 0.5)
    # at least 30 000 renders and validation on >= 100 render crops (issue 29)
    assert lmo.renders[0]["images"] >= 30000 and s["val_images_per_object"] * 8 >= 100
    assert (RECIPES_DIR.parent / "data" / "models" / "default.pt").is_file()
    quick = load_recipe("quick")
    assert len(quick.stages) >= 2
    # issue 30's learning-rate sweep: IPDF on stage 1's data, only the peak lr differing, >= 100 val crops
    sweep = load_recipe("ipdf_sweep")
    lrs = [st.options["lr"] for st in sweep.stages]
    assert len(set(lrs)) == len(lrs) >= 3
    rest = [{k: v for k, v in st.options.items() if k != "lr"} for st in sweep.stages]
    assert all(r == rest[0] for r in rest) and rest[0]["method"] == "ipdf"
    stage1 = o["stage1"]
    assert (rest[0]["images_per_object"], rest[0]["seed"]) == (stage1["images_per_object"], stage1["seed"])
    assert rest[0]["val_images_per_object"] * 5 >= 100


def test_the_lmo_recipe_renders_as_the_readme_did(tmp_path, monkeypatch):
    """Its [[render]] tables become `kipode render`'s options ({lmo} and {out} resolved), and its stage
    trains on what they write, its encoder and decoder from the shipped default.pt."""
    from kipode import recipes
    from kipode.data.bop import lmo_root

    if lmo_root() is None:
        pytest.skip("no LM-O dataset here ({lmo} has nothing to point at)")
    seen = []
    monkeypatch.setattr(recipes, "render_dataset", seen.append)
    lmo = load_recipe("lmo")
    for options in lmo.renders:
        recipes._render(options, tmp_path, progress=False)
    want = {"out": str(tmp_path / "lmo_synth"), "models": str(lmo_root() / "models"),
            "camera": str(lmo_root() / "camera.json"), "distance": [400.0, 1500.0], "background": "photo",
            "layout": "table", "free_fraction": 0.2, "elevation": [0.0, 89.0], "in_front": [0, 2],
            "distractors": [1, 4], "occluders": [0, 2], "objects_per_image": [3, 8]}
    assert [{k: getattr(c, k) for k in want} for c in seen] == [want, want]
    assert [(c.split, c.seed, c.images) for c in seen] == [("train", 0, 30000), ("val", 1, 300)]
    config = recipes._stage_config(lmo.stages[0], lmo, tmp_path, {"device": "cpu"})
    shipped = RECIPES_DIR.parent / "data" / "models" / "default.pt"
    assert config.dataset == want["out"] and config.init_backbone == str(shipped)
    with pytest.raises(ValueError, match="unknown option 'imgs'"):
        recipes._render({"out": "x", "imgs": 3}, tmp_path, progress=False)
