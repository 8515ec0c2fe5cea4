"""tune / tune_batch / tune_cases: the paper's Table 1, the front door's options, and one batch
that mixes every option of the issue "beyond the paper" (criteria, load and 2-DOF weights,
limits, sampled controllers) in a single call. The figures of a tuned family against
python-control are in tests/test_report.py."""

import csv
import json
import math

import control
import numpy as np
import pytest
import scipy.optimize
from reference import (
    criterion,
    eq3_target,
    python_control_runs,
    scipy_minimum,
    search_objective,
    search_value,
)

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


# (tests/test_failures.py has the full table of bad inputs; these are the rows it lacks)
@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"ts": float("nan"), "po": 1.0}, "ts="),
        ({"ts": 2.5, "po": 1.0, "structure": "PIDF", "tf": -1.0}, "tf="),
        ({"ts": 2.5, "po": 1.0, "upper": (1, 1)}, "upper:"),
        ({"ts": 2.5}, "ts, po"),
        ({"ts": 2.5, "po": 1.0, "refine": 0}, "refine="),
    ],
)
def test_bad_arguments_give_one_line_errors(kwargs, fragment):
    with pytest.raises(ValueError) as info:
        sj.tune(([1], [1, 3, 3, 1]), **kwargs)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


# --- the front door passes every case option through -------------------------------------------


def test_tune_and_tune_batch_pass_case_options_to_every_case(monkeypatch):
    seen = []

    def cases_back(cases, options=None, **kwargs):  # what would be tuned, without tuning
        seen.append(options)
        return list(cases)

    monkeypatch.setattr(sj.api, "tune_cases", cases_back)
    options = {
        "criterion": "itae",
        "load_weight": 2.0,
        "setpoint_weight": 0.5,
        "derivative_weight": 0.0,
        "mt_max": 1.3,
        "u_max": 10.0,
        "sample_time": 0.05,
    }
    cases = sj.tune_batch([([1], [1, 1]), "1/(s+1)^3"], ts=2.5, po=[1.0, 5.0], starts=8, **options)
    assert len(cases) == 4 and seen[-1].starts == 8
    assert [(c.ts, c.po) for c in cases] == [(2.5, 1.0), (2.5, 5.0)] * 2
    for case in cases:
        for name, value in options.items():
            assert getattr(case, name) == value, name
    case = sj.tune("1/(s+1)^3", 2.5, 1.0, "PIDF", tf=0.1, noise_max=20.0, ms_max=1.5, seed=3)
    assert (case.noise_max, case.ms_max, case.tf, seen[-1].seed) == (20.0, 1.5, 0.1, 3)


# --- one batch mixing every option: the optima, the trends, the limits, the exports ------------

TS, PO = 2.5, 1.0


TUNED = [
    # (name, plant, ts, po, structure, tf, case options)
    ("itae third", "1/(s+1)^3", TS, PO, "PID", None, {"criterion": "itae"}),
    ("itae second", "1/(s+1)^2", TS, PO, "PID", None, {"criterion": "itae"}),
    ("itae pidf", "1/((s+1)*(0.5*s+1))", TS, 2.0, "PIDF", 0.1, {"criterion": "itae"}),
    ("ise third", "1/(s+1)^3", TS, PO, "PID", None, {"criterion": "ise"}),
    ("ise first", "1/(s+1)", TS, PO, "PI", None, {"criterion": "ise"}),
    ("ise second", "1/(s+1)^2", TS, PO, "PID", None, {"criterion": "ise"}),
    ("iae third", "1/(s+1)^3", TS, PO, "PID", None, {}),
    (
        "2-dof third",
        "1/(s+1)^3",
        TS,
        PO,
        "PID",
        None,
        {"setpoint_weight": 0.3, "derivative_weight": 0.7},
    ),
]
LOADED = [
    ("load 1", "1/(s+1)^3", TS, PO, "PID", None, {"load_weight": 1.0}),
    ("load 10", "1/(s+1)^3", TS, PO, "PID", None, {"load_weight": 10.0}),
    ("load pi", "1/(s+1)^2", TS, PO, "PI", None, {"load_weight": 1.0}),
]
SAMPLE_TIMES = (TS / 50, TS / 20, TS / 8)


def _cases(rows):
    return [
        sj.make_case(plant, ts, po, structure, tf=tf, name=name, **options)
        for name, plant, ts, po, structure, tf, options in rows
    ]


CONFLICT = [
    # an unstable plant with a dead time: every stabilising controller has Mt >= e^{pL} = 1.65
    ("mt conflict", "exp(-0.5*s)/(s-1)", 4.0, 10.0, "PIDF", 0.05, {"mt_max": 1.3}),
]
SAMPLED_ROWS = [
    (f"h=Ts/{round(TS / h)}", "1/(s+1)^3", TS, PO, "PID", None, {"sample_time": h})
    for h in SAMPLE_TIMES
]
LOOSE = {"ms_max": 1e6, "mt_max": 1e6, "u_max": 1e6, "noise_max": 1e6}


def _limited(name, po=PO, lower=None, **limits):
    return (name, "1/(s+1)^3", TS, po, "PIDF", 0.1, {"lower": lower, **LOOSE, **limits})


LIMITS = [
    _limited("free po 10", po=10.0),
    _limited("free"),
    _limited("mt", po=10.0, mt_max=1.1),
    _limited("u", u_max=13.0),
    _limited("noise", noise_max=13.0),
    _limited("noise conflict", lower=(2.0, 0.0, 0.0), noise_max=1.0),  # Kp alone is 2
    _limited("mt conflict bound", lower=(5.0, 0.0, 0.0), mt_max=1.05),  # Kp >= 5: Mt near 1.4
    _limited("u conflict", lower=(2.0, 0.0, 0.0), u_max=1.0),  # u(0+) >= Kp >= 2
]
# in one call: criteria, load and 2-DOF weights, limits, three sample times, a dead time
PARTS = {"tuned": TUNED, "loaded": LOADED, "sampled": SAMPLED_ROWS, "limits": LIMITS}
ROWS = [row for rows in PARTS.values() for row in rows] + CONFLICT


@pytest.fixture(scope="module")
def mixed():
    cases = _cases(ROWS)
    return cases, sj.tune_cases(cases)


def _part(mixed, name):
    cases, results = mixed
    start = 0
    for key, rows in PARTS.items():
        if key == name:
            return cases[start : start + len(rows)], results[start : start + len(rows)]
        start += len(rows)
    raise KeyError(name)


@pytest.fixture(scope="module")
def tuned(mixed):
    return _part(mixed, "tuned")


@pytest.fixture(scope="module")
def loaded(mixed):
    return _part(mixed, "loaded")


@pytest.fixture(scope="module")
def sampled(mixed):
    return _part(mixed, "sampled")


@pytest.fixture(scope="module")
def limited(mixed):
    return _part(mixed, "limits")


def reference_minimum(case, starts=((1.0, 1.0, 1.0),)):
    """The least of SciPy's differential evolution (``scipy_minimum``) and Nelder-Mead runs
    from fixed normalised starts, on the same objective: differential evolution alone can
    settle in a wide high-gain basin (the ITAE of 1/(s+1)^3 at 0.65, twice the optimum)."""
    best, _ = scipy_minimum(case)
    evaluate, scale, free = search_objective(case)
    index = np.nonzero(free)[0]

    def value(z):
        theta = np.zeros(3)
        theta[index] = 10.0**z
        return evaluate((theta * scale)[None])[0]

    for start in starts:
        run = scipy.optimize.minimize(
            value,
            np.log10(np.asarray(start)[index]),
            method="Nelder-Mead",
            options={"xatol": 1e-8, "fatol": 1e-12, "maxfev": 400},
        )
        best = min(best, float(run.fun))
    return best


def _check_optimum(case, result, slack=1.02):
    ours = search_value(case, [result.kp, result.ki, result.kd])
    assert result.stable and result.status in (sj.Status.SUCCESSFUL, sj.Status.GAIN_AT_UPPER_BOUND)
    assert ours == pytest.approx(result.objective, rel=1e-9)  # no penalty: the same value
    reference = reference_minimum(case)
    assert ours <= slack * reference, f"{case.name}: {ours:.6g} vs SciPy {reference:.6g}"


@pytest.mark.parametrize(
    "index", [0, 1, 2, 3, 4, 5, 7], ids=[TUNED[i][0] for i in (0, 1, 2, 3, 4, 5, 7)]
)
def test_itae_ise_and_two_dof_optima_reach_scipys(tuned, index):
    cases, results = tuned
    assert results[index].criterion == cases[index].criterion
    _check_optimum(cases[index], results[index])


def test_the_itae_optimum_is_not_the_iae_optimum(tuned):
    cases, results = tuned
    itae, iae = results[0], results[6]
    t = itae.t
    values = []
    for result in (itae, iae):  # the ITAE of both sets of gains, by python-control
        y, _, _ = python_control_runs(cases[0], (result.kp, result.ki, result.kd), t)
        values.append(criterion("itae", t, eq3_target(t) - y))
    assert values[0] == pytest.approx(itae.objective, rel=1e-9)
    assert values[1] > 1.15 * values[0]  # the IAE gains are clearly not ITAE-optimal
    assert iae.kp == pytest.approx(2.8653, rel=0.01)  # ... and they are the paper's
    assert abs(itae.kd / iae.kd - 1) > 0.1


@pytest.mark.parametrize("index", [0, 2], ids=[LOADED[i][0] for i in (0, 2)])
def test_load_weighted_optima_reach_scipys(loaded, index):
    cases, results = loaded
    _check_optimum(cases[index], results[index])


def test_a_larger_load_weight_trades_tracking_for_load_rejection(tuned, loaded):
    _, results = loaded
    ordered = [tuned[1][6], results[0], results[1]]  # w = 0, 1, 10 on 1/(s+1)^3
    t = ordered[0].t
    tracking, load = [], []
    for weight, result in zip((0.0, 1.0, 10.0), ordered, strict=True):
        y, _, y_load = python_control_runs(tuned[0][6], (result.kp, result.ki, result.kd), t)
        tracking.append(criterion("iae", t, eq3_target(t) - y))
        load.append(float(np.trapezoid(np.abs(y_load), t)))
        assert result.load_iae == pytest.approx(load[-1], rel=1e-9)
        assert result.objective == pytest.approx(tracking[-1] + weight * load[-1], rel=1e-9)
    assert load[0] > load[1] > load[2]
    assert tracking[0] < tracking[1] < tracking[2]


def test_a_slower_sample_costs_objective(sampled):
    cases, results = sampled
    objectives = [r.objective for r in results]
    assert all(r.stable and r.status == sj.Status.SUCCESSFUL for r in results)
    assert [r.sample_time for r in results] == list(SAMPLE_TIMES)
    assert objectives[0] < objectives[1] < objectives[2]
    continuous = 0.12214  # the paper's continuous optimum (shared/reference/paper-numbers.json)
    assert continuous < objectives[0]


def test_a_sampled_optimum_reaches_scipys(sampled):
    cases, results = sampled
    _check_optimum(cases[1], results[1])


# --- limits in the search ----------------------------------------------------------------------


def _figures(case, result):
    """Mt on a dense grid, the peak |u| by python-control and Kp + Kd/Tf."""
    omega = np.logspace(-4, 4, 200001) / TS
    s = 1j * omega
    c = result.kp + result.ki / s + result.kd * s / (case.tf * s + 1)
    loop = c / (s + 1) ** 3
    _, u, _ = python_control_runs(case, (result.kp, result.ki, result.kd), result.t)
    return {
        "mt_max": float(np.max(np.abs(loop / (1 + loop)))),
        "u_max": float(np.max(np.abs(u))),
        "noise_max": result.kp + result.kd / case.tf,
    }


@pytest.mark.parametrize(
    "index, name, free", [(2, "mt_max", 0), (3, "u_max", 1), (4, "noise_max", 1)]
)
def test_a_feasible_limit_is_met_within_one_percent(limited, index, name, free):
    cases, results = limited
    case, result = cases[index], results[index]
    limit = getattr(case, name)
    assert result.stable and result.status == sj.Status.SUCCESSFUL, result.status
    figure = _figures(case, result)[name]
    assert figure <= limit * 1.01
    unlimited = _figures(cases[free], results[free])[name]
    assert unlimited > 1.2 * limit  # the limit binds ...
    assert result.objective > results[free].objective  # ... and costs tracking
    assert result.objective == pytest.approx(
        search_value(case, [result.kp, result.ki, result.kd]), rel=1e-3
    )


@pytest.mark.parametrize(
    "index, name, status",
    [
        (5, "noise_max", sj.Status.NOISE_LIMIT_EXCEEDED),
        (6, "mt_max", sj.Status.MT_LIMIT_EXCEEDED),
        (7, "u_max", sj.Status.U_LIMIT_EXCEEDED),
    ],
)
def test_a_limit_that_conflicts_with_the_bounds_is_reported(limited, index, name, status):
    cases, results = limited
    case, result = cases[index], results[index]
    assert result.stable and result.status == status
    assert _figures(case, result)[name] > 1.01 * getattr(case, name)
    record = result.to_dict()
    assert not any(isinstance(v, float) and math.isnan(v) for v in record.values())
    assert all(math.isfinite(v) for v in (result.objective, result.load_iae, result.mt))


STATUS = {
    "noise conflict": sj.Status.NOISE_LIMIT_EXCEEDED,
    "mt conflict bound": sj.Status.MT_LIMIT_EXCEEDED,
    "u conflict": sj.Status.U_LIMIT_EXCEEDED,
    "mt conflict": sj.Status.MT_LIMIT_EXCEEDED,
}
CASE_KEYS = (
    "structure",
    "ts",
    "po",
    "tf",
    "criterion",
    "load_weight",
    "setpoint_weight",
    "derivative_weight",
    "sample_time",
    "ms_max",
    "mt_max",
    "u_max",
    "noise_max",
)


def test_the_mixed_batch_returns_every_case_in_order_with_finite_figures(mixed):
    cases, results = mixed
    assert len(results) == len(ROWS) == len(cases)
    for case, result in zip(cases, results, strict=True):
        assert result.name == case.name
        for key in CASE_KEYS:
            assert getattr(result, key) == getattr(case, key), (case.name, key)
        assert result.stable, case.name
        for key in ("kp", "ki", "kd", "objective", "iae", "load_iae", "load_peak", "mt", "ms"):
            assert math.isfinite(getattr(result, key)), (case.name, key)
        record = result.to_dict()
        assert not any(isinstance(v, float) and math.isnan(v) for v in record.values())
        want = STATUS.get(case.name, (sj.Status.SUCCESSFUL, sj.Status.GAIN_AT_UPPER_BOUND))
        assert result.status in (want if isinstance(want, tuple) else (want,)), case.name


def test_a_limit_no_stabilising_controller_can_meet_is_reported(mixed):
    # for a plant with a right-half-plane pole p and a dead time L, T(p) = 1 forces
    # max |T(jw)| >= e^{pL} for every stabilising controller (here e^0.5 = 1.65 > 1.3)
    cases, results = mixed
    case, result = cases[-1], results[-1]
    assert result.stable and result.status == sj.Status.MT_LIMIT_EXCEEDED
    s = 1j * np.logspace(-4, 4, 400001) / case.ts
    c = result.kp + result.ki / s + result.kd * s / (case.tf * s + 1)
    loop = c * np.exp(-0.5 * s) / (s - 1)
    dense = float(np.max(np.abs(loop / (1 + loop))))
    assert dense >= math.exp(0.5) * (1 - 1e-6)
    assert result.mt == pytest.approx(dense, rel=1e-6)
    poles = control.poles(
        control.feedback(
            control.tf(*control.pade(0.5, 8))
            * control.tf([1], [1, -1])
            * (
                result.kp
                + result.ki / control.tf("s")
                + result.kd * control.tf("s") / (case.tf * control.tf("s") + 1)
            ),
            1,
        )
    )
    assert np.all(poles.real < 0)


def test_json_and_csv_carry_the_new_options(mixed, tmp_path):
    cases, results = mixed
    records = json.loads(results.to_json())
    path = tmp_path / "mixed.csv"
    results.to_csv(str(path))
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(records) == len(rows) == len(cases)
    for case, result, record, row in zip(cases, results, records, rows, strict=True):
        assert record["name"] == row["name"] == case.name
        assert record["criterion"] == row["criterion"] == case.criterion
        assert record["status"] == row["status"] == result.status.label
        for key in ("load_iae", "load_peak", "mt", "setpoint_weight", "derivative_weight"):
            assert record[key] == getattr(result, key), key
            assert float(row[key]) == pytest.approx(record[key], rel=1e-12), key
        for key in ("sample_time", "mt_max", "u_max", "noise_max", "ms_max"):
            value = getattr(case, key)
            assert record[key] == value, key
            if value is None:
                assert row[key] == "", key
            else:
                assert float(row[key]) == value, key
        assert record["tf"] == (case.tf if case.structure == "PIDF" else None)
    sampled = [i for i, case in enumerate(cases) if case.sample_time]
    assert [records[i]["sample_time"] for i in sampled] == list(SAMPLE_TIMES)
    assert records[0]["sample_time"] is None and rows[0]["sample_time"] == ""
    assert records[-1]["status"] == "mt_limit_exceeded"
