"""Training recipes: every stage of a model's training in one TOML file, run by one command.

A recipe lists the stages of a training, each a :class:`kipode.config.TrainConfig`, and the data it
renders first; ``python -m kipode train --recipe PATH_OR_NAME --out DIR`` (:func:`run_recipe`) runs
them all. A name (``quick``, ``default``, ``lmo``) is the file ``recipes/<name>.toml`` at the root of
the repository kipode is installed from (:data:`RECIPES_DIR`; the package is installed editable, so
the recipes stay beside the models they reproduce, not inside the package); anything else is a path.
The format (read with the standard library's ``tomllib``)::

    [recipe]
    description = "what it makes"

    [defaults]                 # TrainConfig fields shared by every stage (TrainConfig's own otherwise)
    dataset = "synthetic"
    batch_size = 32

    [[render]]                 # optional: `python -m kipode render`, before the stages (resumable)
    out = "{out}/lmo_synth"    # its options by their names: models, camera, split, images, seed, ...

    [[stage]]
    name = "stage1"            # trains in DIR/stage1
    epochs = 64

    [[stage]]
    name = "stage2"
    init = "stage1"            # starts from DIR/stage1/model.pt (a stage's name, or a path)
    lr = 1e-3

    [[stage]]
    name = "stage8"
    init = "stage2"
    repeat = 3                 # stage8-1, stage8-2, stage8-3: each from the weights of the one before

The keys of ``[defaults]`` and a ``[[stage]]`` are TrainConfig's fields, any of them (``method``,
``sigma``, ``precision``, ...), except ``out``, ``resume``, ``quick``, ``export`` and ``half``, which
the runner sets; an unknown key is an error naming the file, the stage and the valid keys.
``init`` and ``init_backbone`` naming an earlier stage mean its ``model.pt`` (a repeated stage's
last run); any other value is a path. Strings may hold ``{out}`` (DIR), ``{repo}`` (the repository
root) and ``{lmo}`` (the LM-O dataset, :func:`kipode.data.bop.lmo_root`).

Running:

* Resumable at any point. Stage ``s`` trains in ``DIR/s`` with ``resume`` on, so a run killed and
  started again continues each stage from its ``last.pt`` (the steps since it are redone exactly),
  and a finished stage (``DIR/s/stage.json`` says ``"done"``) is skipped: the weights end as those
  of an uninterrupted run. A stage already started with other settings (the recipe edited under
  the run) is refused; stages added at the end are run.
* Data. The stages with ``dataset = "synthetic"`` share one folder, ``DIR/synthetic`` (linked from
  each ``DIR/s/synthetic``): its images are drawn one by one from the seed, so a later stage with
  more images per object extends it. Such stages must agree on ``seed``, ``objects`` and
  ``val_images_per_object``, and ``images_per_object`` may not shrink from one to the next.
* Records: ``DIR/train.log`` (every line of every stage; each start of the command appends),
  ``DIR/history.json`` (the finished stages' histories end to end,
  :func:`kipode.history.join_histories`, with each stage's name and folder) and
  ``DIR/loss_curve.png`` (:func:`kipode.viz.plot_stage_history`); ``DIR/recipe.toml`` is the
  recipe as first run.
* Options of the run, not of the recipe (:data:`RUN_OPTIONS`: ``device``, ``precision``,
  ``workers``, ``threads``, ...) apply to every stage and win over the recipe's values: the same
  recipe runs on a CPU or a GPU. Beside ``--recipe`` any other training option is an error (the
  recipe sets it; edit a copy of the recipe instead).
* Quick mode (``--quick``, ``KIPODE_QUICK=1``, ``CI=true``) never shrinks a recipe: it runs as
  written, and ``--quick`` with ``--recipe`` is an error. The quick recipe is ``--recipe quick``.
* torchrun: every process runs the recipe and trains each stage together
  (:mod:`kipode.distributed`); rank 0 alone renders and writes the records.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

from kipode import distributed
from kipode._env import quick_mode
from kipode._io import atomic_write_text
from kipode.checkpoint import export_model
from kipode.config import TrainConfig
from kipode.data.bop import lmo_root
from kipode.data.render_config import RenderConfig, render_dataset
from kipode.history import join_histories
from kipode.methods import check_run_config, load_method
from kipode.train import train

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib

__all__ = ["Stage", "Recipe", "RECIPES_DIR", "RUN_OPTIONS", "recipe_path", "load_recipe", "run_recipe"]

#: Where recipe names are looked up: ``recipes/`` at the repository's root.
RECIPES_DIR = Path(__file__).resolve().parents[1] / "recipes"
#: The TrainConfig fields a run may set beside a recipe (they change where and how fast it runs, and
#: what it logs, not what it learns; ``precision`` is here for the CPUs and GPUs without bfloat16).
RUN_OPTIONS = ("device", "precision", "workers", "threads", "cache_gb", "checkpoint_minutes", "log_every",
               "progress", "plot")
_RUNNER_SETS = ("out", "resume", "quick", "export", "half")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_TOP_KEYS = ("recipe", "defaults", "render", "stage")


@dataclass(frozen=True)
class Stage:
    """One training run of a recipe.

    Attributes:
        name: its folder under the output folder (``stage8-3`` for the third run of ``stage8``).
        group: the recipe's stage it belongs to (``stage8``; its own name unless repeated).
        options: its TrainConfig fields as the recipe gives them (defaults merged in; placeholders
            and stage references unresolved).
    """

    name: str
    group: str
    options: dict


@dataclass(frozen=True)
class Recipe:
    """A parsed recipe: its stages in order (repeats expanded) and the data it renders first."""

    name: str
    path: Path
    description: str
    text: str
    renders: tuple[dict, ...]
    stages: tuple[Stage, ...]


def recipe_path(name_or_path: str | Path) -> Path:
    """The file of a recipe: a path as given, or ``RECIPES_DIR / f"{name}.toml"`` for a bare name.

    Raises:
        FileNotFoundError: neither exists (the message lists the recipes of :data:`RECIPES_DIR`).
    """
    p = Path(name_or_path)
    if p.is_file():
        return p
    if p.suffix != ".toml" and len(p.parts) == 1 and (RECIPES_DIR / f"{p}.toml").is_file():
        return RECIPES_DIR / f"{p}.toml"
    names = sorted(q.stem for q in RECIPES_DIR.glob("*.toml")) if RECIPES_DIR.is_dir() else []
    raise FileNotFoundError(f"recipe: {str(name_or_path)!r} is neither a file nor a recipe name; the "
                            f"recipes in {RECIPES_DIR}: {', '.join(names) or 'none'}")


def _check_options(options: Mapping, where: str) -> dict:
    fields = [f.name for f in dataclasses.fields(TrainConfig)]
    allowed = [f for f in fields if f not in _RUNNER_SETS]
    for key in options:
        if key in _RUNNER_SETS:
            raise ValueError(f"{where}: {key!r} is set by the runner (out: DIR/<stage>, resume: always; "
                             "export and half: the command line's --export/--half); remove it")
        if key not in fields:
            raise ValueError(f"{where}: unknown key {key!r}; the keys are TrainConfig's fields: "
                             f"{', '.join(allowed)}")
    return dict(options)


def load_recipe(name_or_path: str | Path) -> Recipe:
    """Read and check a recipe (see the module's docstring for the format).

    Every stage's settings are checked here (:meth:`kipode.config.TrainConfig.check`), before anything
    runs. Returns a :class:`Recipe`.

    Raises:
        FileNotFoundError: no such recipe.
        ValueError: a TOML error, an unknown key, a bad or repeated stage name, a reference to a
            stage that does not come before, bad settings, or synthetic stages that cannot share
            their data; each naming the file and the stage.

    Example:
        >>> r = load_recipe("quick")
        >>> [s.name for s in r.stages], r.stages[1].options["init"]
        (['a', 'b'], 'a')
    """
    path = recipe_path(name_or_path)
    text = path.read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML ({err})") from err
    unknown = sorted(set(doc) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"{path}: unknown top-level keys {unknown}; a recipe has [recipe], [defaults], "
                         "[[render]] and [[stage]]")
    head = doc.get("recipe", {})
    defaults = _check_options(doc.get("defaults", {}), f"{path} [defaults]")
    raw = doc.get("stage", [])
    if not isinstance(raw, list) or not raw:
        raise ValueError(f"{path}: needs at least one [[stage]] table")
    stages: list[Stage] = []
    for k, table in enumerate(raw, start=1):
        table = dict(table)
        name = table.pop("name", None)
        where = f"{path} [[stage]] {name or k}"
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"{where}: needs a name of letters, digits, '_', '-' or '.' (its folder)")
        repeat = table.pop("repeat", 1)
        if isinstance(repeat, bool) or not isinstance(repeat, int) or repeat < 1:
            raise ValueError(f"{where}: repeat must be a positive int, got {repeat!r}")
        options = {**defaults, **_check_options(table, where)}
        earlier = {s.name: s for s in stages} | {s.group: s for s in stages}
        for key in ("init", "init_backbone"):
            ref = options.get(key)
            if ref in {s.group for s in stages}:  # a repeated stage means its last run
                options[key] = [s.name for s in stages if s.group == ref][-1]
            elif isinstance(ref, str) and _NAME.match(ref) and not ref.endswith(".pt") and ref not in earlier:
                raise ValueError(f"{where}: {key} = {ref!r} names no earlier stage (earlier: "
                                 f"{', '.join(dict.fromkeys(s.group for s in stages)) or 'none'}); "
                                 "give an earlier stage's name or a path to a .pt file")
        names = [name] if repeat == 1 else [f"{name}-{j}" for j in range(1, repeat + 1)]
        if any(s.name in names or s.group == name for s in stages):
            raise ValueError(f"{where}: the stage name {name!r} is used twice")
        for j, run_name in enumerate(names):
            opts = dict(options) if j == 0 else {**options, "init": names[j - 1]}
            stages.append(Stage(run_name, name, opts))
    for s in stages:
        try:
            check_run_config(TrainConfig(**s.options, out="x"))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path} [[stage]] {s.group}: {err}") from err
    _check_shared_data(stages, path)
    renders = tuple(dict(r) for r in doc.get("render", []))
    for r in renders:
        if "out" not in r:
            raise ValueError(f"{path} [[render]]: needs 'out' (e.g. \"{{out}}/data\")")
    return Recipe(name=str(head.get("name", path.stem)), path=path,
                  description=str(head.get("description", "")), text=text, renders=renders,
                  stages=tuple(stages))


def _check_shared_data(stages, path) -> None:
    """The synthetic stages write one folder: same seed, objects and validation images; no shrinking."""
    d = TrainConfig()
    synthetic = [s for s in stages if s.options.get("dataset", d.dataset) == "synthetic"]
    prev = None
    for s in synthetic:
        key = {k: s.options.get(k, getattr(d, k)) for k in ("seed", "objects", "val_images_per_object")}
        n = s.options.get("images_per_object", d.images_per_object)
        if prev is not None:
            (pname, pkey, pn) = prev
            diff = sorted(k for k in key if key[k] != pkey[k])
            if diff:
                raise ValueError(f"{path} [[stage]] {s.group}: its synthetic data would share DIR/synthetic "
                                 f"with stage {pname}'s but differs in {diff}; give one of them another "
                                 "dataset (a rendered folder)")
            if n < pn:
                raise ValueError(f"{path} [[stage]] {s.group}: images_per_object {n} is below stage "
                                 f"{pname}'s {pn}; the shared DIR/synthetic only grows")
        prev = (s.group, key, n)


def _placeholders(value, out: Path):
    if isinstance(value, list):
        return [_placeholders(v, out) for v in value]
    if not isinstance(value, str) or "{" not in value:
        return value
    if "{lmo}" in value:
        value = value.replace("{lmo}", str(lmo_root(required=True)))
    return value.replace("{out}", str(out)).replace("{repo}", str(RECIPES_DIR.parent))


def _stage_config(stage: Stage, recipe: Recipe, out: Path, overrides: Mapping) -> TrainConfig:
    options = {k: _placeholders(v, out) for k, v in stage.options.items()}
    names = {s.name for s in recipe.stages}
    for key in ("init", "init_backbone"):
        if options.get(key) in names:
            options[key] = str(out / options[key] / "model.pt")
    return check_run_config(TrainConfig(**{**options, **overrides, "out": str(out / stage.name),
                                           "resume": True}))


def _render(options: Mapping, out: Path, progress: bool) -> None:
    valid = [f.name for f in dataclasses.fields(RenderConfig)]
    for key in options:
        if key not in valid:
            raise ValueError(f"[[render]]: unknown option {key!r}; the options of `kipode render`: "
                             f"{sorted(valid)}")
    values = {k: _placeholders(v, out) for k, v in options.items()}
    render_dataset(RenderConfig(**{"progress": progress, **values}))


def _marker(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _link_data(stage_dir: Path, out: Path) -> None:
    """``stage_dir/synthetic`` -> ``../synthetic``: the stages share one synthetic data folder."""
    link = stage_dir / "synthetic"
    (out / "synthetic").mkdir(parents=True, exist_ok=True)
    stage_dir.mkdir(parents=True, exist_ok=True)
    if not link.exists() and not link.is_symlink():
        link.symlink_to(Path("..") / "synthetic", target_is_directory=True)


def _write_records(recipe: Recipe, out: Path, done: list[Stage], plot: bool) -> dict | None:
    groups: dict[str, list[Stage]] = {}
    for s in done:
        groups.setdefault(s.group, []).append(s)
    runs = [[json.loads((out / s.name / "history.json").read_text()) for s in g] for g in groups.values()]
    if not runs:
        return None
    info = [{"name": name, "folders": [s.name for s in g]} for name, g in groups.items()]
    joined = join_histories(runs, info=info, block=1)
    joined = {"recipe": recipe.name, "path": str(recipe.path), **joined}
    atomic_write_text(out / "history.json", json.dumps(joined, indent=1))
    if plot:
        from kipode.viz_history import plot_stage_history

        fig = plot_stage_history(joined, title=f"recipe {recipe.name}")
        fig.savefig(out / "loss_curve.png")
        import matplotlib.pyplot as plt

        plt.close(fig)
    return joined


def _file_log(path: Path, log: Callable[[str], None]) -> Callable[[str], None]:
    def write(line: str) -> None:
        with open(path, "a", encoding="utf-8") as f:
            f.write(line.rstrip("\n") + "\n")
        log(line)

    return write


def run_recipe(recipe: Recipe | str | Path, out: str | Path, *, overrides: Mapping | None = None,
               export: str | None = None, half: bool = False,
               log: Callable[[str], None] | None = None) -> dict:
    """Run every stage of a recipe into ``out`` (``python -m kipode train --recipe``), resumably.

    Args:
        recipe: a :class:`Recipe`, or a name or path for :func:`load_recipe`.
        out: the output folder: ``out/<stage>/`` per stage, the records beside them.
        overrides: :data:`RUN_OPTIONS` fields applied to every stage (``{"device": "cuda"}``).
        export: also copy the last stage's model to this ``.pt`` path
            (:func:`kipode.checkpoint.export_model`).
        half: store the exported model in float16.
        log: where the lines go besides ``out/train.log`` (default: stderr).

    Returns:
        ``{"out", "model" (the last stage's model.pt), "export", "stages" (the names run or skipped),
        "history" (the joined record)}``.

    Raises:
        ValueError: an option outside :data:`RUN_OPTIONS`, or a stage started with other settings.
    """
    from tqdm.auto import tqdm


    if not isinstance(recipe, Recipe):
        recipe = load_recipe(recipe)
    overrides = dict(overrides or {})
    bad = sorted(set(overrides) - set(RUN_OPTIONS))
    if bad:
        raise ValueError(f"overrides: {bad} are set by the recipe; a run may set only "
                         f"{', '.join(RUN_OPTIONS)}")
    out = Path(out)
    configs = [_stage_config(s, recipe, out, overrides) for s in recipe.stages]  # all checked up front
    ctx = distributed.setup(configs[0].device)
    if ctx.main:
        out.mkdir(parents=True, exist_ok=True)
        log = _file_log(out / "train.log", log or (lambda s: tqdm.write(s, file=sys.stderr)))
        if not (out / "recipe.toml").exists():
            atomic_write_text(out / "recipe.toml", recipe.text)
    else:
        log = lambda s: None  # noqa: E731 - rank 0 logs for all
    log(f"recipe {recipe.name} ({recipe.path}): {len(recipe.stages)} stages into {out}, started "
        f"{time.strftime('%Y-%m-%d %H:%M:%S')}" + (f" on {ctx.world} processes" if ctx.world > 1 else ""))
    if quick_mode():
        log("quick mode is on (KIPODE_QUICK=1 or CI=true); a recipe runs as written, quick mode does not "
            "shrink it")
    with distributed.main_first():
        if ctx.main:
            for r in recipe.renders:
                _render(r, out, progress=configs[0].progress)
    done: list[Stage] = []
    joined = None
    for k, (stage, config) in enumerate(zip(recipe.stages, configs), start=1):
        distributed.barrier()  # every process reads the markers rank 0 wrote
        folder = out / stage.name
        marker = _marker(folder / "stage.json")
        recorded = json.loads(json.dumps(stage.options))
        if marker is not None and marker["options"] != recorded:
            diff = sorted(k for k in set(marker["options"]) | set(recorded)
                          if marker["options"].get(k) != recorded.get(k))
            raise ValueError(f"{folder}: stage {stage.name} was started with other settings (differing: "
                             f"{diff}); give a new --out, or run the recipe it started with "
                             f"({out / 'recipe.toml'})")
        if marker is not None and marker.get("done"):
            log(f"stage {stage.name} ({k}/{len(recipe.stages)}): done in {folder}, skipped")
            done.append(stage)
            continue
        if ctx.main:
            atomic_write_text(folder / "stage.json", json.dumps({"name": stage.name, "done": False,
                                                                 "options": recorded}, indent=1))
            if config.dataset == "synthetic":
                _link_data(folder, out)
        distributed.barrier()
        log(f"stage {stage.name} ({k}/{len(recipe.stages)}) in {folder}: "
            + ", ".join(f"{key} {value}" for key, value in stage.options.items()))
        train(config, log=log)
        if ctx.main:
            atomic_write_text(folder / "stage.json", json.dumps({"name": stage.name, "done": True,
                                                                 "options": recorded}, indent=1))
        done.append(stage)
        if ctx.main:
            joined = _write_records(recipe, out, done, plot=config.plot)
    if ctx.main and joined is None:
        joined = _write_records(recipe, out, done, plot=False)
    model = out / recipe.stages[-1].name / "model.pt"
    exported = None
    if export and ctx.main:
        exported = str(export_model(model, export, half=half, clock_key=load_method(model).clock_key))
        log(f"exported the model to {exported}")
    distributed.barrier()
    log(f"recipe {recipe.name}: all {len(recipe.stages)} stages done; model {model}")
    return {"out": str(out), "model": str(model), "export": exported, "stages": [s.name for s in done],
            "history": joined}
