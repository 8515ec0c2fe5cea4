"""tune / tune_batch: the paper's Table 1 and agreement with independent computations."""

import math

import control
import numpy as np
import pytest
from reference import independent_figures_of

import sostiae_jax as sj

PAPER_SOSTIAE = {  # Table 1 of the paper, SOSTIAE rows: (Kp, Ki, Kd, IAE)
    "1/(s+1)": (0.8218, 1.3517, 0.0, 0.8696),
    "1/(s+1)^2": (2.2108, 1.1993, 0.5475, 0.8803),
    "1/(s+1)^3": (2.8653, 1.1718, 2.6221, 0.9555),
}


def test_table1_gains_and_iae(paper_batch):
    for result, (kp, ki, kd, iae) in zip(paper_batch, PAPER_SOSTIAE.values(), strict=True):
        assert result.kp == pytest.approx(kp, rel=0.01)
        assert result.ki == pytest.approx(ki, rel=0.01)
        if kd == 0.0:
            assert abs(result.kd) < 1e-3
        else:
            assert result.kd == pytest.approx(kd, rel=0.01)
        assert result.iae == pytest.approx(iae, rel=0.005)
        assert result.stable and result.status == sj.Status.SUCCESSFUL
        assert result.dt == 0.01 and result.t[-1] == pytest.approx(12.5)


def test_table1_matches_the_reference_file(paper_batch, paper_numbers):
    rows = [r for r in paper_numbers["table1"] if r["method"] == "SOSTIAE"]
    for result, row in zip(paper_batch, rows, strict=True):
        assert result.kp == pytest.approx(row["kp"], rel=0.01)
        assert result.iae == pytest.approx(row["iae"], rel=0.005)


def test_paper_pidtune_rows_reproduce(paper_numbers):
    for row in (r for r in paper_numbers["table1"] if r["method"] == "pidtune"):
        result = sj.evaluate(
            (row["num"], row["den"]), row["kp"], row["ki"], row["kd"], ts=2.5, po=1.0
        )
        assert result.iae == pytest.approx(row["iae"], rel=0.005)
        assert result.stable


def test_objective_is_the_papers_optimum(paper_batch):
    # the 20-start optimum of eq. (4) quoted in shared/reference/paper-numbers.json
    for result, best in zip(paper_batch, (0.14927, 0.08584, 0.12214), strict=True):
        assert result.objective == pytest.approx(best, rel=1e-3)


FAMILY = [
    # (plant, delay, ts, po, structure, tf)
    (([1], [1, 1]), 0.0, 2.5, 1.0, "PID", None),
    (([1], [1, 2, 1]), 0.0, 2.5, 1.0, "PID", None),
    (([1], [1, 3, 3, 1]), 0.0, 2.5, 1.0, "PID", None),
    (([-0.5, 1], [1, 3, 3, 1]), 0.0, 8.0, 2.0, "PID", None),  # non-minimum-phase zero
    (([1], [1, 1, 0]), 0.0, 6.0, 5.0, "PID", None),  # integrator
    (([1], [1, 1, -2]), 0.0, 4.0, 5.0, "PID", None),  # open-loop unstable
    (([1], [1, 4, 6, 4, 1]), 0.0, 10.0, 1.0, "PI", None),
    (([1], [1, 0.2, 1]), 0.0, 5.0, 5.0, "PIDF", 0.05),  # lightly damped pair
    (([2], [10, 1]), 0.0, 20.0, 0.0, "PI", None),  # gain and time scale, PO = 0
    (([1, 0.5], [1, 1]), 0.0, 3.0, 2.0, "PIDF", 0.1),  # biproper plant
    (([1], [1, 1]), 1.0, 8.0, 2.0, "PI", None),  # dead time
    (([1], [1, 2, 1]), 0.5, 6.0, 2.0, "PID", None),  # dead time, ideal derivative
]


@pytest.fixture(scope="module")
def family():
    cases = [sj.make_case(p, ts, po, s, tf=tf, delay=d) for p, d, ts, po, s, tf in FAMILY]
    return cases, sj.tune_cases(cases)


def test_every_figure_agrees_with_python_control(family):
    cases, results = family
    for case, result in zip(cases, results, strict=True):
        ref = independent_figures_of(result)
        label = f"{case.plant.label()} {case.structure}"
        assert result.stable == ref["stable"], label
        assert result.objective == pytest.approx(ref["objective"], rel=0.005), label
        assert result.iae == pytest.approx(ref["iae"], rel=0.005), label
        if result.stable:
            assert abs(result.overshoot - ref["overshoot"]) < 0.05, label
            assert abs(result.settling_time - ref["settling_time"]) <= result.dt + 1e-9, label


def test_family_results_are_stable_and_finite(family):
    _, results = family
    for result in results:
        assert result.stable, result.plant.label()
        assert result.status in (sj.Status.SUCCESSFUL, sj.Status.GAIN_AT_UPPER_BOUND)
        assert all(math.isfinite(v) for v in (result.kp, result.ki, result.kd, result.objective))
        assert result.max_pole_real < 0


def test_poles_agree_with_python_control(family):
    cases, results = family
    for result in results[:10]:
        poles = np.sort_complex(control.poles(result.loop()))
        np.testing.assert_allclose(np.sort_complex(result.poles), poles, rtol=1e-6, atol=1e-8)


def test_controller_is_a_python_control_object(paper_batch):
    result = paper_batch[2]
    controller = result.controller()
    assert isinstance(controller, control.TransferFunction)
    np.testing.assert_allclose(controller.num[0][0], [result.kd, result.kp, result.ki])


def test_same_seed_same_gains_and_batch_equals_single(paper_batch):
    single = sj.tune(([1], [1, 3, 3, 1]), 2.5, 1.0)
    again = sj.tune(([1], [1, 3, 3, 1]), 2.5, 1.0)
    assert (single.kp, single.ki, single.kd) == (again.kp, again.ki, again.kd)
    batched = paper_batch[2]
    for key in ("kp", "ki", "kd", "objective", "iae"):
        assert getattr(single, key) == pytest.approx(getattr(batched, key), rel=1e-6)


def test_different_seed_reaches_the_same_objective(paper_batch):
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    other = sj.tune_batch(plants, ts=2.5, po=1.0, seed=7)
    for mine, theirs in zip(paper_batch, other, strict=True):
        assert theirs.objective == pytest.approx(mine.objective, rel=0.005)


def test_user_target_trajectory_path():
    # a target given as samples (here the eq. 3 curve itself, coarsely sampled) tunes the same
    t = np.linspace(0, 12.5, 300)
    target = sj.target_response(t, 2.5, 1.0)
    result = sj.tune(([1], [1, 3, 3, 1]), target=(t, target))
    assert result.kp == pytest.approx(2.8653, rel=0.02)
    assert result.t[-1] == pytest.approx(12.5)


def test_exports(paper_batch):
    records = paper_batch.records()
    assert [r["kp"] for r in records] == pytest.approx(list(paper_batch.kp))
    assert set(sj.RESULT_KEYS) <= set(records[0])
    csv_text = paper_batch.to_csv()
    assert csv_text.splitlines()[0].split(",") == list(sj.RESULT_KEYS)
    assert len(csv_text.splitlines()) == 4
    assert '"status": "successful"' in paper_batch[0].to_json()


def test_negative_gain_plant_reports_zero_gains():
    # non-negative gains cannot control -1/(s+1)^3: the best stable point is no control at all
    result = sj.tune(([-1], [1, 3, 3, 1]), 2.5, 1.0)
    assert result.stable and (result.kp, result.ki, result.kd) == (0.0, 0.0, 0.0)
    assert result.status == sj.Status.ZERO_GAINS


def test_unstable_negative_gain_plant_reports_no_stable_solution():
    result = sj.tune(([-1], [1, 1, -2]), 2.5, 1.0)
    assert not result.stable
    assert result.status == sj.Status.NO_STABLE_SOLUTION
    assert result.settling_time == math.inf
    assert result.to_dict()["settling_time"] is None
    assert result.max_pole_real > 0


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"ts": 0.0, "po": 1.0}, "ts="),
        ({"ts": 2.5, "po": 100.0}, "po="),
        ({"ts": 2.5, "po": -1.0}, "po="),
        ({"ts": float("nan"), "po": 1.0}, "ts="),
        ({"ts": 2.5, "po": 1.0, "structure": "PD"}, "structure="),
        ({"ts": 2.5, "po": 1.0, "structure": "PIDF"}, "tf:"),
        ({"ts": 2.5, "po": 1.0, "structure": "PIDF", "tf": -1.0}, "tf="),
        ({"ts": 2.5, "po": 1.0, "lower": (1, 1, 1), "upper": (0, 0, 0)}, "lower, upper"),
        ({"ts": 2.5, "po": 1.0, "upper": (1, 1)}, "upper:"),
        ({"ts": 2.5}, "ts, po"),
        ({"ts": 2.5, "po": 1.0, "starts": 0}, "starts="),
        ({"ts": 2.5, "po": 1.0, "refine": 0}, "refine="),
    ],
)
def test_bad_arguments_give_one_line_errors(kwargs, fragment):
    with pytest.raises(ValueError) as info:
        sj.tune(([1], [1, 3, 3, 1]), **kwargs)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_ideal_pid_on_biproper_plant_suggests_pidf():
    with pytest.raises(ValueError, match="PIDF"):
        sj.tune(([1, 0.5], [1, 1]), 2.5, 1.0, structure="PID")
