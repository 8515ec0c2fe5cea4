"""Robust (multi-model) tuning: families, the minimax and mean designs, statuses, front doors."""

import json

import numpy as np
import pytest
from reference import scipy_minimum, search_objective

import sostiae_jax as sj
from sostiae_jax.batching import Problem
from sostiae_jax.cli import main

GAIN_FAMILY = ("k/(s+1)^3", {"k": (0.7, 1.4)})


@pytest.fixture(scope="module")
def gain_designs():
    family = sj.plant_family(GAIN_FAMILY[0], points=3, **GAIN_FAMILY[1])
    worst = sj.tune_robust(family, 4.0, 5.0, "PID", aggregate="max")
    mean = sj.tune_robust(family, 4.0, 5.0, "PID", aggregate="mean")
    return family, worst, mean


def test_plant_family_grid_and_samples():
    grid = sj.plant_family("k*exp(-L*s)/(T*s+1)", k=(1.0, 2.0), T=(0.5, 2.0, 3), L=0.1, points=2)
    assert len(grid) == 2 * 3 * 1
    assert grid[0].name == "k=1, T=0.5, L=0.1" and grid[-1].name == "k=2, T=2, L=0.1"
    assert grid[-1].delay == pytest.approx(0.1)
    np.testing.assert_allclose(grid[-1].num, [1.0]) and np.testing.assert_allclose(
        grid[-1].den, [1.0, 0.5]
    )  # 2/(2s+1) = 1/(s+0.5), monic
    samples = sj.plant_family("k/(T*s+1)", samples={"k": [1, 2, 3], "T": [1, 1, 2]})
    assert [p.name for p in samples] == ["k=1, T=1", "k=2, T=1", "k=3, T=2"]


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"k": (1.4, 0.7)}, "reversed"),
        ({"k": ()}, "empty"),
        ({"k": (0.7, float("nan"))}, "finite"),
        ({"k": (0.7, 1.4), "x": 1.0}, "x"),
        ({}, "ranges"),
        ({"samples": {"k": []}}, "samples"),
        ({"k": (0.7, 1.4), "points": 0}, "points="),
    ],
)
def test_bad_family_parameters(kwargs, fragment):
    with pytest.raises(ValueError) as info:
        sj.plant_family("k/(s+1)^3", **kwargs)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_unknown_name_in_the_expression():
    with pytest.raises(ValueError, match="unknown name 'T'"):
        sj.plant_family("k/(T*s+1)", k=(1.0, 2.0))


@pytest.mark.parametrize(
    "plants, kwargs, fragment",
    [
        ([], {}, "empty"),
        (["1/(s+1)"], {}, "tune is the call"),
        ("1/(s+1)", {}, "list of member"),
        (["1/(s+1)", "2/(s+1)"], {"aggregate": "median"}, "aggregate="),
        (["1/(s+1)", "2/(s+1)"], {"aggregate": "mean", "weights": [1.0]}, "one per member"),
        (["1/(s+1)", "2/(s+1)"], {"aggregate": "mean", "weights": [1.0, -1.0]}, "positive"),
        (["1/(s+1)", "2/(s+1)"], {"weights": [1.0, 1.0]}, "only with aggregate='mean'"),
        (["1/(s+1)", "2/(s+1)"], {"chunksize": 4}, "chunksize"),
    ],
)
def test_bad_robust_arguments(plants, kwargs, fragment):
    with pytest.raises(ValueError) as info:
        sj.tune_robust(plants, 4.0, 5.0, "PI", **kwargs)
    assert fragment in str(info.value) and "\n" not in str(info.value)


def test_worst_case_design_ties_and_beats_the_mean_and_nominal_designs(gain_designs):
    family, worst, mean = gain_designs
    assert worst.stable and worst.status == sj.Status.SUCCESSFUL
    values = sorted(m.objective for m in worst.members)
    # the minimax optimum sits where the two extreme members' objectives are equal
    assert values[-1] == pytest.approx(values[-2], rel=1e-3)
    assert worst.objective == pytest.approx(values[-1])
    assert worst.objective < 0.95 * max(m.objective for m in mean.members)
    nominal = sj.tune(family[1], 4.0, 5.0, "PID")
    applied = sj.evaluate_cases(
        [sj.make_case(p, 4.0, 5.0) for p in family],
        np.tile([nominal.kp, nominal.ki, nominal.kd], (3, 1)),
    )
    assert worst.objective < max(applied.objective)
    assert mean.objective == pytest.approx(np.mean([m.objective for m in mean.members]))
    assert mean.objective <= np.mean([m.objective for m in worst.members])


def test_members_are_the_evaluated_members_at_the_shared_gains(gain_designs):
    family, worst, _ = gain_designs
    assert [m.name for m in worst.members] == [p.name for p in family]  # input order
    again = sj.evaluate_cases(
        [sj.make_case(p, 4.0, 5.0) for p in family], np.tile([worst.kp, worst.ki, worst.kd], (3, 1))
    )
    np.testing.assert_allclose(worst.members.objective, again.objective, rtol=1e-12)
    assert worst.settling_time == max(again.settling_time)
    assert worst.overshoot == max(again.overshoot)
    assert worst.ms == pytest.approx(max(again.ms))


@pytest.mark.parametrize("aggregate", ["max", "mean"])
def test_robust_designs_reach_the_scipy_optimum_of_the_aggregate(gain_designs, aggregate):
    family, worst, mean = gain_designs
    result = worst if aggregate == "max" else mean
    cases = tuple(sj.make_case(p, 4.0, 5.0) for p in family)
    problem = Problem(cases, aggregate, (1 / 3, 1 / 3, 1 / 3))
    reference, _ = scipy_minimum(problem)
    evaluate, _, _ = search_objective(problem)
    ours = evaluate(np.array([[result.kp, result.ki, result.kd]]))[0]
    assert ours == pytest.approx(result.objective, rel=1e-9)
    assert ours <= 1.01 * reference


def test_a_lag_family_with_dead_time_reaches_the_scipy_optimum():
    family = sj.plant_family("exp(-L*s)/(T*s+1)", T=(0.5, 2.0), L=0.3, points=2)
    result = sj.tune_robust(family, 5.0, 2.0, "PI")
    cases = tuple(sj.make_case(p, 5.0, 2.0, "PI") for p in family)
    reference, _ = scipy_minimum(Problem(cases, "max", (0.5, 0.5)))
    assert result.stable and result.objective <= 1.02 * reference


def test_a_family_no_controller_stabilises_is_a_status():
    result = sj.tune_robust(["1/(s+1)", "-1/(s-1)"], 4.0, 5.0, "PI", starts=8, hops=0)
    assert not result.stable and result.status == sj.Status.NO_STABLE_SOLUTION
    assert result.unstable_members == [1]
    assert result.to_dict()["unstable_members"] == [1]


def test_a_design_grid_of_robust_problems_in_one_call():
    family = sj.plant_family("k/(s+1)^2", k=(0.8, 1.25), points=2)
    batch = sj.tune_robust(family, ts=[3.0, 4.0, 6.0], po=5.0, structure="PI", starts=8)
    assert isinstance(batch, sj.RobustBatch) and len(batch) == 3
    assert [r.members[0].ts for r in batch] == [3.0, 4.0, 6.0]
    two = sj.tune_robust_batch([family, family[::-1]], 4.0, 5.0, "PI", starts=8)
    assert len(two) == 2 and two[0].kp == pytest.approx(two[1].kp, rel=1e-6)  # order-free


def test_cli_tune_robust_json(capsys):
    argv = ["tune-robust", "--plant", "k/(s+1)^2", "--param", "k=0.8:1.25:2", "--ts", "4"]
    assert main([*argv, "--po", "5", "--structure", "PI", "--starts", "8", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert {"kp", "ki", "kd", "tf", "objective", "stable", "status", "members"} <= set(record)
    assert len(record["members"]) == 2
    for member in record["members"]:
        assert {"objective", "iae", "settling_time", "overshoot", "stable", "ms"} <= set(member)
    assert record["objective"] == pytest.approx(max(m["objective"] for m in record["members"]))


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--plant", "k/(s+1)", "--param", "k"], "--param"),
        (["--plant", "k/(s+1)", "--param", "k=a:b"], "numbers"),
        (["--plant", "k/(s+1)", "--plant", "1/(s+2)", "--param", "k=1:2:2"], "one --plant"),
        (["--plant", "1/(s+1)"], "tune is the call"),
    ],
)
def test_cli_tune_robust_bad_input(argv, fragment, capsys):
    assert main(["tune-robust", *argv, "--ts", "4", "--po", "5"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sostiae-jax: error:") and fragment in err and err.count("\n") == 1


def test_sweep_with_a_family(tmp_path):
    import csv

    config = tmp_path / "sweep.toml"
    config.write_text(
        "[grid]\nts = [4.0]\npo = [5.0]\n[options]\nstarts = 8\n"
        '[[plant]]\nname = "nominal"\nexpr = "1/(s+1)^2"\nstructure = "PI"\n'
        '[[family]]\nname = "gain"\nexpr = "k/(s+1)^2"\nparameters = {k = [0.8, 1.25]}\n'
        'points = 2\nstructure = "PI"\n'
    )
    output = tmp_path / "out.csv"
    assert main(["sweep", str(config), "-o", str(output), "--no-progress"]) == 0
    with open(output, newline="") as stream:
        rows = list(csv.DictReader(stream))
    assert [r["name"] for r in rows] == ["nominal", "gain"]
    assert rows[0]["members"] == "" and rows[1]["members"] == "2" and rows[1]["aggregate"] == "max"
    assert float(rows[1]["objective"]) > 0 and rows[1]["status"] == "successful"
