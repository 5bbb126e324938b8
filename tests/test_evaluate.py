import json
import math

import pytest
import torch

from kipode import ShapeError
from kipode.calibration import coverage, credible_mass_bounds, randomized_credible_mass
from kipode.distribution import LOG_UNIFORM
from kipode.evaluate import (
    EvalCase,
    evaluate_cases,
    mean_ll,
    mean_ll_over_objects,
    mean_ll_per_object,
    symmetric_mass,
    uniform_ll,
    upper_bound,
)
from kipode.oracle import oracle_log_heatmaps
from kipode.so3 import grid_size

# ----------------------------------------------------------------------------- pure metrics


def test_reference_values_match_the_paper():
    assert math.isclose(uniform_ll(), -2.2895, abs_tol=1e-4) and uniform_ll() == LOG_UNIFORM
    assert [grid_size(s) for s in range(6)] == [72, 576, 4608, 36864, 294912, 2359296]
    assert [round(upper_bound(s), 1) for s in (2, 3, 4, 5)] == [6.1, 8.2, 10.3, 12.4]
    # each level adds log 8 nats
    assert math.isclose(upper_bound(4) - upper_bound(3), math.log(8))
    with pytest.raises(ValueError, match="recursion"):
        upper_bound(-1)
    with pytest.raises(TypeError, match="recursion"):
        upper_bound(2.0)


def test_mean_ll_averages_objects_equally():
    per = mean_ll_per_object({"box": [4.0, 6.0, 8.0], "bowl": [-1.0]})
    assert per == {"box": 6.0, "bowl": -1.0}
    # the dataset score weighs each object once, not each image
    assert mean_ll_over_objects(per) == 2.5
    assert mean_ll([1.0, 2.0]) == 1.5
    with pytest.raises(ValueError, match="empty"):
        mean_ll([])
    with pytest.raises(ValueError, match="finite"):
        mean_ll([1.0, float("-inf")])
    with pytest.raises(ValueError, match="empty"):
        mean_ll_over_objects({})


# ----------------------------------------------------------------------------- known distributions

from kipode.distribution import RotationDistribution  # noqa: E402
from kipode.so3 import healpix_grid, random_rotations  # noqa: E402


def test_uniform_distribution_scores_uniform_and_is_calibrated():
    u = RotationDistribution.uniform(2, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    R = random_rotations(4000, generator=g, dtype=torch.float64)
    torch.testing.assert_close(u.log_likelihood(R), torch.full((4000,), uniform_ll(), dtype=torch.float64))
    lo, hi = credible_mass_bounds(u, R)
    # every cell ties: the credible mass could be anything in [0, 1]
    torch.testing.assert_close(lo, torch.zeros_like(lo))
    torch.testing.assert_close(hi, torch.ones_like(hi))
    c = randomized_credible_mass(u, R, generator=g)
    for a, f in coverage(c).items():
        assert abs(f - a) < 0.03, (a, f)


def test_point_mass_reaches_the_upper_bound():
    s, j = 2, 1234
    ld = torch.full((grid_size(s),), -math.inf, dtype=torch.float64)
    ld[j] = 0.0
    d = RotationDistribution.from_log_density(s, ld)
    R = d.grid[j]
    assert math.isclose(float(d.log_likelihood(R)), upper_bound(s), rel_tol=1e-12)
    assert float(symmetric_mass(d, R, torch.eye(3)[None])) == pytest.approx(1.0)
    lo, hi = credible_mass_bounds(d, R)
    assert (float(lo), float(hi)) == pytest.approx((0.0, 1.0))
    # any other cell: every bit of mass is more probable than it
    lo, hi = credible_mass_bounds(d, d.grid[0])
    assert (float(lo), float(hi)) == pytest.approx((1.0, 1.0))


def test_symmetric_mass_collects_every_equivalent():
    Rz180 = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))
    S = torch.stack([torch.eye(3, dtype=torch.float64), Rz180])
    R0 = random_rotations(1, generator=torch.Generator().manual_seed(5), dtype=torch.float64)[0]
    grid = healpix_grid(2, dtype=torch.float64)
    bump = lambda c: torch.exp(40.0 * (((grid * c).sum((-1, -2)) - 1) / 2 - 1))  # noqa: E731
    d = RotationDistribution.from_log_density(2, torch.log(bump(R0) + bump(R0 @ Rz180)))
    plain = float(symmetric_mass(d, R0, S[:1]))
    both = float(symmetric_mass(d, R0, S))
    assert both == pytest.approx(2 * plain, rel=0.05)
    # batch shapes
    Rb = R0.expand(2, 3, 3, 3)
    assert symmetric_mass(d, Rb, S).shape == (2, 3)
    with pytest.raises(ShapeError, match="symmetries"):
        symmetric_mass(d, R0, torch.eye(3))


# ----------------------------------------------------------------------------- the protocol

R_CROP = 48
K_CROP = torch.tensor([[300.0, 0.0, 23.5], [0.0, 300.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _oracle_cases(n_per_object=3, sigma=1.5, seed=0):
    """Cases with oracle heatmaps around the true keypoints of random poses (no rendering)."""
    from kipode.camera import project, transform_points

    g = torch.Generator().manual_seed(seed)
    cases = []
    for name in ("a", "b"):
        kp = (torch.rand(8, 3, generator=g, dtype=torch.float64) - 0.5) * 0.08
        for R in random_rotations(n_per_object, generator=g, dtype=torch.float64):
            t = torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)
            kp2d = project(transform_points(R, t, kp), K_CROP)
            h = oracle_log_heatmaps(kp2d, R_CROP, sigma).float()
            sym = torch.stack([torch.eye(3), torch.diag(torch.tensor([-1.0, -1.0, 1.0]))]).double()
            cases.append(EvalCase(name, h, kp, K_CROP, t + 0.002, R, t, sym if name == "b" else None))
    return cases


def test_evaluate_cases_json_schema_and_values():
    cases = _oracle_cases()
    res = evaluate_cases(cases, recursion=1, translation_steps=3, progress=False)
    js = res.to_json()
    fields = {"mean_ll", "mean_ll_ci", "spread_deg", "spread_deg_ci", "coverage", "coverage_ci"}
    assert set(js) == {"method", "recursion", "uniform_ll", "upper_bound", "objects"} | fields
    assert js["method"] == "kipode"
    assert js["recursion"] == 1 and js["uniform_ll"] == uniform_ll() and js["upper_bound"] == upper_bound(1)
    assert set(js["objects"]) == {"a", "b"}
    for o in [js, *js["objects"].values()]:  # every number beside its 95 % interval
        assert set(o) - {"n", "objects", "method", "recursion", "uniform_ll", "upper_bound"} == fields
        assert set(o["coverage"]) == set(o["coverage_ci"]) == {"0.5", "0.9", "0.95"}
        assert all(0.0 <= v <= 1.0 for v in o["coverage"].values())
        lo, hi = o["mean_ll_ci"]
        assert lo <= o["mean_ll"] <= hi and o["spread_deg_ci"][0] <= o["spread_deg"] <= o["spread_deg_ci"][1]
        assert all(c[0] <= o["coverage"][a] <= c[1] for a, c in o["coverage_ci"].items())
    assert all(o["n"] == 3 for o in js["objects"].values())
    json.loads(json.dumps(js))  # plain JSON
    # the per-crop values, on request, are the ones the means average
    crops = res.to_json(crops=True)["crops"]
    assert crops["a"]["log_likelihood"] == res.objects["a"].log_likelihoods
    assert sum(crops["b"]["log_likelihood"]) / 3 == pytest.approx(js["objects"]["b"]["mean_ll"])
    # the dataset score is the mean of the objects' scores, each between uniform-ish and the bound
    assert js["mean_ll"] == pytest.approx((js["objects"]["a"]["mean_ll"] + js["objects"]["b"]["mean_ll"]) / 2)
    assert uniform_ll() < js["mean_ll"] <= upper_bound(1)
    # recomputed directly from the distribution
    from kipode.distribution import rotation_distribution

    c0 = cases[0]
    d = rotation_distribution(c0.log_heatmaps, c0.keypoints, c0.K, c0.t_est, recursion=1, translation_steps=3)
    assert res.objects["a"].log_likelihoods[0] == pytest.approx(float(d.log_likelihood(c0.R)))
    assert res.objects["b"].symmetric_masses and not res.objects["a"].symmetric_masses
    assert all(s >= t - 1e-9 for s, t in zip(res.objects["b"].symmetric_masses, res.objects["b"].true_masses))
    table = res.table()
    assert "upper bound" in table and "uniform" in table and "\na " in table


def test_uniform_heatmaps_evaluate_to_the_uniform_score():
    cases = _oracle_cases(2)
    for c in cases:
        c.log_heatmaps = torch.full_like(c.log_heatmaps, -math.log(R_CROP * R_CROP))
    res = evaluate_cases(cases, recursion=1, translation_steps=3, progress=False)
    assert res.mean_ll == pytest.approx(uniform_ll(), abs=1e-5)
    for o in res.objects.values():
        assert o.spread_deg == pytest.approx(math.degrees(math.pi / 2 + 2 / math.pi), abs=3.0)


def test_calibration_by_method_on_cases():
    from kipode.evaluate import calibration_by_method

    cases = _oracle_cases(1)
    cov = calibration_by_method(cases, ("coupled", 4.0, "independent"), recursion=1, translation_steps=3,
                                progress=False)
    assert list(cov) == ["coupled", "tau=4", "independent"]
    assert all(set(v) == {0.5, 0.9, 0.95} and all(0 <= f <= 1 for f in v.values()) for v in cov.values())


def test_recursion_sweep_dense_and_refined():
    from kipode.evaluate import recursion_sweep

    cases = _oracle_cases(1)
    sw = recursion_sweep(cases, (0, 1), dense_max=0, translation_steps=3, progress=False)
    assert sw.recursions == [0, 1] and sw.upper_bound == [upper_bound(0), upper_bound(1)]
    kw = dict(true_position=True, translation_steps=3, progress=False)
    dense0 = evaluate_cases(cases, recursion=0, **kw).mean_ll
    assert sw.mean_ll[0] == pytest.approx(dense0)
    dense1 = evaluate_cases(cases, recursion=1, **kw).mean_ll
    assert abs(sw.mean_ll[1] - dense1) < 0.3  # coarse-to-fine close to dense
    assert all(m <= b for m, b in zip(sw.mean_ll, sw.upper_bound))
    assert set(sw.per_object) == {"a", "b"} and len(sw.seconds) == 2


def test_cli_evaluate_writes_the_json(tmp_path, capsys):
    from kipode.cli import main
    from kipode.data.synthetic import write_dataset
    from kipode.objects import make_object

    root = tmp_path / "bop"
    write_dataset(root, [make_object("box"), make_object("clamp")], split="test", n_images=3, width=160,
                  height=120, K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]], size_px=(50.0, 70.0),
                  objects_per_image=(2, 2), progress=False, seed=3)
    out = tmp_path / "out.json"
    rc = main(["evaluate", "--oracle", "2", "--dataset", str(root), "--images-per-object", "2",
               "--recursion", "1", "--seed", "1", "--translation-steps", "3", "--json", str(out),
               "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "box" in printed and "clamp" in printed and "upper bound" in printed
    js = json.loads(out.read_text())
    assert {"recursion", "uniform_ll", "upper_bound", "mean_ll", "objects", "approximations",
            "processes"} <= set(js)
    assert js["processes"] == 1  # one process without torchrun
    assert list(js["objects"]) == ["box", "clamp"] and all(o["n"] == 2 for o in js["objects"].values())
    assert list(js["approximations"]) == ["coupled"]
    assert js["approximations"]["coupled"]["mean_ll"] == js["mean_ll"]
    # an oracle network beats the uniform distribution
    assert js["mean_ll"] > uniform_ll()
    # the same protocol through the Python API, on the crop dataset the command builds
    from kipode.data.bop import BopDataset
    from kipode.data.crops import CropDataset
    from kipode.evaluate import evaluate_model, make_cases
    from kipode.keypoints import default_keypoints

    kp = default_keypoints()
    crops = CropDataset(BopDataset(root, split="test"), kp, crop_size=64, seed=1)
    res = evaluate_model(None, None, crops, images_per_object=2, recursion=1, keypoints=kp, oracle_sigma=2.0,
                         translation_steps=3, seed=1, progress=False)
    assert res.to_json()["objects"]["box"]["mean_ll"] == pytest.approx(js["objects"]["box"]["mean_ll"])
    # the symmetric oracle: the box (no symmetry) scores the same, the clamp's mass is split over its twin
    rc = main(["evaluate", "--oracle", "2", "--oracle-symmetric", "--dataset", str(root),
               "--images-per-object", "2", "--recursion", "1", "--seed", "1", "--translation-steps", "3",
               "--json", str(out), "--no-progress"])
    assert rc == 0 and "symmetric oracle heatmaps" in capsys.readouterr().out
    sym = json.loads(out.read_text())["objects"]
    assert sym["box"]["mean_ll"] == pytest.approx(js["objects"]["box"]["mean_ll"])
    assert sym["clamp"]["mean_ll"] < js["objects"]["clamp"]["mean_ll"]
    assert main(["evaluate", "--oracle-symmetric", "--dataset", str(root), "--no-progress"]) == 2
    assert "--oracle-symmetric: needs --oracle" in capsys.readouterr().err
    with pytest.raises(ValueError, match="oracle_symmetries: only for the oracle"):
        make_cases(crops, kp, model=object(), oracle_symmetries={2: torch.eye(3)[None]}, progress=False)
    assert main(["evaluate", "--oracle", "2", "--dataset", str(tmp_path / "missing"), "--no-progress"]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["evaluate", "--oracle", "2", "--dataset", str(root), "--approx", "mixed"]) == 2


def test_run_evaluation_returns_what_the_command_writes(tmp_path, capsys):
    """The command line is a thin layer over the pipeline: the same options give the same numbers."""
    from kipode.cli import main
    from kipode.pipeline import EvalConfig, run_evaluation

    root = _tiny_bop(tmp_path / "bop")
    out = tmp_path / "cli.json"
    assert main(["evaluate", "--oracle", "2", "--dataset", str(root), "--images-per-object", "2",
                 "--recursion", "1", "--seed", "1", "--translation-steps", "3", "--approx", "coupled", "8",
                 "--json", str(out), "--no-progress"]) == 0
    written = json.loads(out.read_text())
    js = run_evaluation(EvalConfig(oracle=2.0, dataset=str(root), images_per_object=2, recursion=1, seed=1,
                                   translation_steps=3, approx=["coupled", "8"], progress=False))
    assert "box" in capsys.readouterr().out
    js = json.loads(json.dumps(js))  # as the file holds it
    for d in (written, js):
        d.pop("seconds")
        for a in d["approximations"].values():
            a.pop("seconds", None)
    assert js == written and list(js["paired"]) == ["coupled - tau=8"]


def _tiny_bop(root, n_images=4):
    from kipode.data.synthetic import write_dataset
    from kipode.objects import make_object

    write_dataset(root, [make_object("box"), make_object("clamp")], split="test", n_images=n_images,
                  width=160, height=120, K=[[266.7, 0, 79.5], [0, 266.9, 59.5], [0, 0, 1]],
                  size_px=(50.0, 70.0), objects_per_image=(2, 2), progress=False, seed=3)
    return root


def test_cli_evaluate_compares_approximations_against_the_exact_answer(tmp_path, capsys):
    from kipode.cli import main

    root = _tiny_bop(tmp_path / "bop")
    out = tmp_path / "out.json"
    base = ["evaluate", "--dataset", str(root), "--images-per-object", "1", "--recursion", "1", "--seed", "1",
            "--translation-steps", "3", "--no-progress"]
    rc = main(base + ["--oracle-pose-noise", "10", "--approx", "coupled", "independent", "8", "calibrated",
                      "robust", "--json", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "pose-uncertain oracle heatmaps (10 degrees" in printed and "side by side" in printed
    assert "calibration crops: 2" in printed and "disjoint from the 2 test crops" in printed
    js = json.loads(out.read_text())
    # the first approximation's fields as before, then every approximation by name
    assert {"recursion", "uniform_ll", "upper_bound", "mean_ll", "objects"} <= set(js)
    names = ["coupled", "independent", "tau=8", "calibrated", "robust"]
    assert list(js["approximations"]) == names
    fields = {"mean_ll", "mean_ll_ci", "coverage", "coverage_ci", "spread_deg", "spread_deg_ci",
              "kl_to_exact", "tau", "objects"}
    for v in js["approximations"].values():
        assert set(v) == fields and set(v["coverage"]) == {"0.5", "0.9", "0.95"}
        assert v["kl_to_exact"] is not None and v["kl_to_exact"] >= 0  # the exact answer is the reference
        assert list(v["objects"]) == ["box", "clamp"]
        assert all(set(o) == fields - {"objects"} | {"n"} for o in v["objects"].values())
    assert js["approximations"]["coupled"]["mean_ll"] == js["mean_ll"]
    taus = {name: v["tau"] for name, v in js["approximations"].items()}
    assert taus["coupled"] is None and taus["robust"] is None and taus["tau=8"] == 8.0
    assert 1.0 <= taus["calibrated"] <= 16.0 and taus["calibrated"] == js["calibration"]["tau_mean_ll"]
    assert js["calibration"]["validation_crops"] == 2 and js["exact"]["mean_ll"] > uniform_ll()
    # every pair's paired difference on the same crops, earlier minus later
    assert len(js["paired"]) == 10 and set(js["paired"]["coupled - independent"]) == {"mean", "ci"}
    d = js["paired"]["coupled - independent"]
    assert d["mean"] == pytest.approx(js["mean_ll"] - js["approximations"]["independent"]["mean_ll"])
    assert d["ci"][0] <= d["mean"] <= d["ci"][1]
    # without an exact answer: no KL, the same keys
    rc = main(base + ["--oracle", "2", "--approx", "independent", "robust", "--json", str(out)])
    assert rc == 0
    js = json.loads(out.read_text())
    assert list(js["approximations"]) == ["independent", "robust"] and "exact" not in js
    assert all(v["kl_to_exact"] is None for v in js["approximations"].values())
    assert js["approximations"]["independent"]["mean_ll"] == js["mean_ll"]
    # bad combinations get one clear line
    capsys.readouterr()
    for bad, message in [(["--approx", "coupled", "coupled"], "'coupled' is given twice"),
                         (["--approx", "calibrated", "--images-per-object", "5"], "no instances beyond"),
                         (["--approx", "coupled", "--calibration-images", "2"], "only with --approx calib"),
                         (["--oracle-pose-noise", "0"], "--oracle-pose-noise"),
                         (["--oracle-pose-noise", "10", "--checkpoint", "x.pt"], "give one of them"),
                         (["--approx", "tau=0"], "approx")]:
        oracle = [] if "--oracle-pose-noise" in bad else ["--oracle", "2"]
        assert main(base + oracle + bad) == 2, bad
        assert message in capsys.readouterr().err, bad


def test_the_protocol_takes_callable_approximations():
    from kipode.evaluate import calibration_by_method, recursion_sweep

    def by_hand(log_p):  # Eq. 6 written out
        return log_p.mean(-1)

    cases = _oracle_cases(1)
    kw = dict(recursion=1, translation_steps=3, progress=False)
    mine, coupled = evaluate_cases(cases, approx=by_hand, **kw), evaluate_cases(cases, **kw)
    for name, o in mine.to_json()["objects"].items():
        assert o["mean_ll"] == pytest.approx(coupled.to_json()["objects"][name]["mean_ll"], abs=1e-5)
    assert "approx by_hand" in mine.table()
    cov = calibration_by_method(cases, ("coupled", by_hand, "robust"), **kw)
    assert list(cov) == ["coupled", "by_hand", "robust"]
    sweep = recursion_sweep(cases, (0, 1), approx=by_hand, dense_max=1, translation_steps=3, progress=False)
    assert len(sweep.mean_ll) == 2
    with pytest.raises(ValueError, match="approx: 'calibrated' is a tau fitted"):
        evaluate_cases(cases, approx="calibrated", **kw)


def test_the_json_records_a_synthetic_seeds_role_and_warns_off_test_seeds(tmp_path, capsys):
    """Seed 1 chose the shipped model (data/seeds.toml): the command says so on the terminal and in
    the JSON."""
    from kipode.pipeline import EvalConfig, _finish, _seed_role

    config = EvalConfig(dataset="synthetic", seed=1, json=str(tmp_path / "a.json"))
    assert _seed_role(config) == "model-selection"
    assert "seed 1 has the role 'model-selection'" in capsys.readouterr().err
    returned = _finish({"mean_ll": 1.0}, config)
    written = json.loads((tmp_path / "a.json").read_text())
    assert written == returned == {"mean_ll": 1.0, "seed": 1, "seed_role": "model-selection"}
    assert _seed_role(EvalConfig(dataset="synthetic", seed=13)) == "test"
    assert capsys.readouterr().err == ""
    assert _seed_role(EvalConfig(dataset=str(tmp_path), seed=1)) is None  # a dataset on disk
