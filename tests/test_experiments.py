"""`sostiae-jax reproduce --quick`: each experiment in its small form, against the paper."""

import csv
import io
import math

import pytest

from sostiae_jax.cli import main
from sostiae_jax.experiments import EXPERIMENTS
from sostiae_jax.reproduce import run


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    return out, run(str(out), quick=True, progress=False)


def test_every_experiment_writes_its_files(quick):
    out, summaries = quick
    assert set(summaries) == set(EXPERIMENTS)
    for summary in summaries.values():
        for path in summary["files"]:
            assert (out / path.split("/")[-1]).stat().st_size > 0


def test_table1_within_the_core_tolerances(quick, paper_numbers):
    _, summaries = quick
    rows = summaries["table1"]["rows"]
    ours = [r for r in rows if r["method"] == "sostiae-jax"]
    published = [r for r in paper_numbers["table1"] if r["method"] == "SOSTIAE"]
    for row, paper in zip(ours, published, strict=True):
        assert row["kp"] == pytest.approx(paper["kp"], rel=0.01)
        assert row["iae"] == pytest.approx(paper["iae"], rel=0.005)
    for row in (r for r in rows if r["method"] == "paper pidtune"):
        assert row["iae"] == pytest.approx(row["paper_iae"], rel=0.005)


def test_astrom_zero_overshoot_design(quick):
    _, summaries = quick
    zero = summaries["astrom"]["zero_overshoot"]
    assert zero is not None and zero.overshoot < 0.1
    assert zero.settling_time <= 6.82 * 1.1


def test_astrom_published_rows_are_measured_and_flagged(quick, paper_numbers):
    _, summaries = quick
    rows = {r["method"]: r for r in summaries["astrom"]["rows"]}
    reference = {
        r["method"]: r for r in paper_numbers["astrom_comparison_pi_on_1_over_(s+1)^3"]["rows"]
    }
    astrom = rows["Astrom et al., Ms = 1.6"]
    assert astrom["iae"] == pytest.approx(reference["Astrom et al., Ms = 1.6"]["iae"], rel=0.005)
    # re-simulated: Ts 10.46, PO 11.67 (the paper's 8.12 / 8.80 are not this loop's figures)
    assert astrom["settling_time"] == pytest.approx(10.46, abs=0.02)
    assert astrom["overshoot"] == pytest.approx(11.67, abs=0.05)
    assert "differs" in astrom["note"]
    assert rows["paper SOSTIAE, closest to Astrom"]["note"] == "agrees"
    assert rows["Ziegler-Nichols"]["iae"] == pytest.approx(4.85, abs=0.01)


def test_design_grid_and_family(quick):
    _, summaries = quick
    grid = summaries["design_grid"]["rows"]
    assert len(grid) == 48 and all(r["stable"] for r in grid)
    family = summaries["plant_family"]["rows"]
    assert all(r["status"] in ("successful", "gain_at_upper_bound") for r in family)
    for row in family:
        assert math.isfinite(row["iae"])
        if row["simc_iae"] is not None:
            assert math.isfinite(row["simc_iae"])


def test_user_target(quick):
    _, summaries = quick
    result = summaries["user_target"]["result"]
    assert result.stable and result.objective < 1.0


def test_reproduce_command_line_runs_one_experiment(tmp_path, capsys):
    assert (
        main(["reproduce", "--out", str(tmp_path), "--quick", "--no-progress", "--only", "table1"])
        == 0
    )
    assert "| 1/(s+1)^3 | sostiae-jax | 2.86" in capsys.readouterr().out
    rows = list(csv.DictReader(io.StringIO((tmp_path / "table1.csv").read_text())))
    assert len(rows) == 9
    assert main(["reproduce", "--only", "nope"]) == 2


def test_an_experiment_runs_alone(tmp_path, capsys):
    from sostiae_jax.experiments import main as experiment

    experiment("user_target", ["--out", str(tmp_path), "--quick"])
    assert "User target:" in capsys.readouterr().out
    assert (tmp_path / "user_target.png").stat().st_size > 0


def test_load_tradeoff(quick):
    _, summaries = quick
    rows = summaries["load_tradeoff"]["rows"]  # w = 0, 1, 10
    assert [r["load_weight"] for r in rows] == [0.0, 1.0, 10.0]
    # a load weight buys load rejection with tracking; the first design is the paper's
    assert rows[0]["kp"] == pytest.approx(2.8653, rel=0.01)
    assert (
        rows[1]["load_iae"] < rows[0]["load_iae"]
        and rows[1]["tracking_iae"] > rows[0]["tracking_iae"]
    )
    assert all(r["ms"] <= 2.0 * 1.01 for r in rows)
    # the load IAE of a loop with integral action is at least 1/Ki (DESIGN-NOTES)
    assert all(r["load_iae"] >= 1.0 / r["ki"] * (1 - 1e-6) for r in rows)


def test_sampling(quick):
    _, summaries = quick
    rows = {(r["plant"], r["h_over_ts"]): r for r in summaries["sampling"]["rows"]}
    assert rows[("1/(s+1)^3", 0.0)]["vs_continuous"] == 1.0
    assert (
        rows[("1/(s+1)^3", 0.2)]["vs_continuous"] > rows[("1/(s+1)^3", 0.04)]["vs_continuous"] > 1.0
    )
    assert all(r["stable"] for r in rows.values())


def test_robust(quick):
    _, summaries = quick
    rows = summaries["robust"]["rows"]
    for family in {r["family"] for r in rows}:
        robust, nominal = (r for r in rows if r["family"] == family)
        assert robust["all_stable"]
        assert robust["worst_objective"] <= nominal["worst_objective"] * (1 + 1e-9)
    assert len(summaries["robust"]["fopdt"]) == 4  # two L/T ratios x (robust, SIMC)
