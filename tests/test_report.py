"""sostiae_jax.report: every reported figure against an independent computation.

The criteria (IAE, ISE, ITAE of target - y), the load figures (``load_iae``, ``load_peak``), the
2-DOF responses, the peak control, Mt, the high-frequency gain, the sampled loop and its
stability, the controller parts and the ``*_limit_exceeded`` statuses, for given gains
(``evaluate``, no search); then the figures of a tuned family of plants. The oracles are
python-control (``tests/reference.py``: ``closed_loops``, ``sampled_response``, the discrete loop
of ``control.c2d``), the RK4 delay line for dead times, and NumPy on dense frequency grids. The
target is eq. (3) by ``control.step_response`` of its transfer function, built here from eqs.
(1)-(2).
"""

import functools
import math

import control
import numpy as np
import pytest
from reference import (
    closed_loops,
    controller,
    criterion,
    eq3_target,
    independent_figures_of,
    reference_part,
    rk4_delay_response,
    sampled_controller,
    sampled_response,
)

import sostiae_jax as sj

TS, PO = 2.5, 1.0  # one horizon (12.5 s, dt = 0.01) for every evaluation: one grid shape
CRITERIA = ("iae", "ise", "itae")


@functools.cache
def _rk4(num, den, delay, gains, t_end, b=1.0, c=1.0, load=0.0):
    return rk4_delay_response(list(num), list(den), delay, *gains, t_end, b=b, c=c, load=load)


def responses(num, den, delay, gains, structure, tf, t, b=1.0, c=1.0):
    """``(y, u or None, y_load)`` on ``t``: python-control's step responses of the three loops
    (u only where ``F/(1 + GC)`` is proper), or the RK4 delay line with a dead time."""
    if delay:
        key = (tuple(num), tuple(den), delay, tuple(gains), float(t[-1]) + 1e-9)
        y = np.interp(t, *_rk4(*key, b=b, c=c))
        y_load = np.interp(t, *_rk4(*key, load=1.0))
        return y, None, y_load
    to_y, to_u, load_to_y = closed_loops(num, den, gains, structure, tf or 0.0, b, c)
    _, y = control.step_response(to_y, t)
    _, y_load = control.step_response(load_to_y, t)
    u = None
    if len(to_u.num[0][0]) <= len(to_u.den[0][0]):
        _, u = control.step_response(to_u, t)
    return y, u, y_load


# (label, num, den, delay, gains, structure, tf)
LOOPS = [
    ("third-order PID", [1], [1, 3, 3, 1], 0.0, (2.87, 1.17, 2.62), "PID", None),
    ("second-order PID", [1], [1, 2, 1], 0.0, (2.2, 1.2, 0.55), "PID", None),
    ("first-order PI", [1], [1, 1], 0.0, (0.8, 1.35, 0.0), "PI", None),
    ("resonant PIDF", [1], [1, 0.2, 1], 0.0, (0.5, 0.6, 0.4), "PIDF", 0.05),
    ("biproper PIDF", [1, 0.5], [1, 1], 0.0, (0.6, 1.5, 0.05), "PIDF", 0.1),
    ("dead time PID", [1], [1, 2, 1], 0.5, (1.0, 0.4, 0.5), "PID", None),
    ("dead time PI", [1], [1, 1], 1.0, (0.3, 0.3, 0.0), "PI", None),
]
LOOP_IDS = [loop[0] for loop in LOOPS]


def _evaluate(loop, **options):
    _, num, den, delay, gains, structure, tf = loop
    return sj.evaluate(
        (num, den), *gains, ts=TS, po=PO, structure=structure, tf=tf, delay=delay, **options
    )


# --- the criteria and the IAE ----------------------------------------------------------------


@pytest.mark.parametrize("loop", LOOPS, ids=LOOP_IDS)
def test_each_criterion_is_the_trapezoid_of_target_minus_python_controls_y(loop):
    _, num, den, delay, gains, structure, tf = loop
    tolerance = 2e-4 if delay else 1e-9  # the RK4 delay line is good to about 1e-5 in y
    for name in CRITERIA:
        result = _evaluate(loop, criterion=name)
        t = result.t
        y, _, _ = responses(num, den, delay, gains, structure, tf, t)
        assert result.criterion == name
        assert result.objective == pytest.approx(
            criterion(name, t, eq3_target(t) - y), rel=tolerance
        ), name
        assert result.iae == pytest.approx(criterion("iae", t, 1.0 - y), rel=tolerance)
        np.testing.assert_allclose(result.y_target, eq3_target(t), atol=1e-12)


def test_a_batch_of_several_horizons_reports_each_case_on_its_own_samples():
    # one group whose responses are padded to the longest grid: the figures of each case come
    # from its own samples only (the report computes them grid by grid)
    gains = np.array([[2.87, 1.17, 2.62], [2.2, 1.2, 0.55], [0.8, 1.35, 0.0], [2.0, 1.0, 1.0]])
    plants = [([1], [1, 3, 3, 1]), ([1], [1, 2, 1]), ([1], [1, 1]), ([1], [1, 3, 3, 1])]
    specs = [(2.5, "iae"), (1.5, "ise"), (4.0, "itae"), (2.5, "ise")]
    cases = [
        sj.make_case(plant, ts, PO, "PID", criterion=name, load_weight=0.5)
        for plant, (ts, name) in zip(plants, specs, strict=True)
    ]
    batch = sj.evaluate_cases(cases, gains)
    assert len({len(r.t) for r in batch}) == 3
    for result, (num, den), (ts, name), k in zip(batch, plants, specs, gains, strict=True):
        t = result.t
        assert t[-1] == pytest.approx(5 * ts)
        y, u, y_load = responses(num, den, 0.0, tuple(k), "PID", None, t)
        want = criterion(name, t, eq3_target(t, ts, PO) - y) + 0.5 * np.trapezoid(np.abs(y_load), t)
        assert result.objective == pytest.approx(want, rel=1e-9), name
        assert result.iae == pytest.approx(criterion("iae", t, 1.0 - y), rel=1e-9)
        assert result.load_iae == pytest.approx(np.trapezoid(np.abs(y_load), t), rel=1e-9)
        assert result.load_peak == pytest.approx(np.max(np.abs(y_load)), rel=1e-9)
        info = control.step_info(y, t, yfinal=1.0, SettlingTimeThreshold=0.02)
        assert result.settling_time == pytest.approx(info["SettlingTime"], abs=1e-9)
        assert result.overshoot == pytest.approx(info["Overshoot"], rel=1e-6, abs=1e-9)
        if u is not None:
            assert result.peak_control == pytest.approx(np.max(np.abs(u)), rel=1e-9)
            assert result.control_variation == pytest.approx(np.sum(np.abs(np.diff(u))), rel=1e-6)


# --- the load disturbance ----------------------------------------------------------------------


@pytest.mark.parametrize("loop", LOOPS, ids=LOOP_IDS)
def test_load_figures_are_python_controls_g_over_1_plus_gc(loop):
    _, num, den, delay, gains, structure, tf = loop
    result = _evaluate(loop)
    t = result.t
    _, _, y_load = responses(num, den, delay, gains, structure, tf, t)
    tolerance = 1e-5 if delay else 1e-9
    assert result.load_iae == pytest.approx(np.trapezoid(np.abs(y_load), t), rel=tolerance)
    assert result.load_peak == pytest.approx(np.max(np.abs(y_load)), rel=tolerance)
    np.testing.assert_allclose(result.y_load, y_load, atol=10 * tolerance)


def test_load_iae_is_one_over_ki_when_y_keeps_its_sign():
    # with integral action the integrated error after a unit load step is exactly 1/Ki, so the
    # IAE is 1/Ki where y never changes sign (up to what the horizon leaves out), else more
    loop = LOOPS[1]  # a well-damped loop: y > 0 throughout
    result = _evaluate(loop)
    _, num, den, delay, gains, structure, tf = loop
    _, _, y_load = responses(num, den, delay, gains, structure, tf, result.t)
    assert y_load[1:].min() > 0.0
    assert result.load_iae == pytest.approx(1.0 / gains[1], rel=2e-3)
    assert result.load_iae < 1.0 / gains[1]  # the tail beyond the horizon is left out
    ringing = _evaluate(LOOPS[3])  # the resonant loop's y changes sign
    assert np.min(ringing.y_load) < 0.0 < np.max(ringing.y_load)
    assert ringing.load_iae > 1.5 / LOOPS[3][4][1]


@pytest.mark.parametrize("name", CRITERIA)
@pytest.mark.parametrize("weight", [0.5, 3.0])
def test_objective_is_the_criterion_plus_the_weighted_load_iae(name, weight):
    loop = LOOPS[0]
    _, num, den, delay, gains, structure, tf = loop
    result = _evaluate(loop, criterion=name, load_weight=weight)
    t = result.t
    y, _, y_load = responses(num, den, delay, gains, structure, tf, t)
    want = criterion(name, t, eq3_target(t) - y) + weight * np.trapezoid(np.abs(y_load), t)
    assert result.objective == pytest.approx(want, rel=1e-9)
    assert result.load_weight == weight


# --- two degrees of freedom ------------------------------------------------------------------

WEIGHTS = [(0.5, 0.0), (1.0, 0.0), (0.3, 0.7)]
TWO_DOF_LOOPS = [LOOPS[0], LOOPS[2], LOOPS[3], LOOPS[5]]


@pytest.mark.parametrize("loop", TWO_DOF_LOOPS, ids=[loop[0] for loop in TWO_DOF_LOOPS])
@pytest.mark.parametrize("b, c", WEIGHTS)
def test_two_dof_responses_are_python_controls_feedback_of_the_two_parts(loop, b, c):
    _, num, den, delay, gains, structure, tf = loop
    result = _evaluate(loop, setpoint_weight=b, derivative_weight=c)
    y, u, _ = responses(num, den, delay, gains, structure, tf, result.t, b, c)
    np.testing.assert_allclose(result.y, y, atol=1e-4 if delay else 1e-9)
    assert (result.setpoint_weight, result.derivative_weight) == (b, c)
    if u is not None:
        np.testing.assert_allclose(result.u, u, atol=1e-9)
        assert result.peak_control == pytest.approx(np.max(np.abs(u)), rel=1e-9)
        assert result.control_variation == pytest.approx(np.sum(np.abs(np.diff(u))), rel=1e-9)


@pytest.mark.parametrize("loop", TWO_DOF_LOOPS, ids=[loop[0] for loop in TWO_DOF_LOOPS])
def test_loop_figures_do_not_depend_on_b_and_c(loop):
    results = [_evaluate(loop, setpoint_weight=b, derivative_weight=c) for b, c in WEIGHTS]
    results.append(_evaluate(loop))
    first = results[-1]
    for result in results[:-1]:
        np.testing.assert_array_equal(np.sort_complex(result.poles), np.sort_complex(first.poles))
        for key in ("gain_margin", "phase_margin", "delay_margin", "ms", "mt", "stable"):
            assert getattr(result, key) == getattr(first, key), key
        assert result.load_iae == pytest.approx(first.load_iae, rel=1e-12)
        assert result.load_peak == pytest.approx(first.load_peak, rel=1e-12)
        np.testing.assert_allclose(result.y_load, first.y_load, rtol=0, atol=1e-12)
    if loop[5] != "PI":  # the setpoint response does depend on them
        assert np.max(np.abs(results[0].y - first.y)) > 1e-3


def test_ideal_pid_with_c_zero_has_a_finite_peak_u_everywhere_equal_to_python_controls():
    for loop in (LOOPS[0], LOOPS[1]):
        _, num, den, delay, gains, structure, tf = loop
        for b in (0.5, 1.0):
            result = _evaluate(loop, setpoint_weight=b, derivative_weight=0.0)
            _, u, _ = responses(num, den, delay, gains, structure, tf, result.t, b, 0.0)
            assert math.isfinite(result.peak_control)
            np.testing.assert_allclose(result.u, u, atol=1e-9)
            assert result.peak_control == pytest.approx(np.max(np.abs(u)), rel=1e-9)
            assert result.u[0] == pytest.approx(gains[0] * b, rel=1e-12)  # u(0+) = Kp b


def _at(system, points):
    return np.array([complex(system(p)) for p in points])


@pytest.mark.parametrize("loop", [LOOPS[0], LOOPS[2], LOOPS[3]], ids=LOOP_IDS[:1] + LOOP_IDS[2:4])
@pytest.mark.parametrize("b, c", WEIGHTS + [(1.0, 1.0)])
def test_controller_and_reference_controller_are_the_c_and_f_parts(loop, b, c):
    _, num, den, delay, gains, structure, tf = loop
    result = _evaluate(loop, setpoint_weight=b, derivative_weight=c)
    s = 1j * np.logspace(-2, 2, 13)
    feedback, reference = result.controller(), result.reference_controller()
    assert isinstance(feedback, control.TransferFunction) and feedback.isctime()
    assert isinstance(reference, control.TransferFunction) and reference.isctime()
    want_c = controller(*gains, structure, tf or 0.0)
    want_f = reference_part(*gains, structure, tf or 0.0, b, c)
    np.testing.assert_allclose(_at(feedback, s), _at(want_c, s), rtol=1e-12)
    np.testing.assert_allclose(_at(reference, s), _at(want_f, s), rtol=1e-12)


# --- Mt, the control signal and the high-frequency gain ---------------------------------------


def _polyval(system, x):
    return np.polyval(system.num[0][0], x) / np.polyval(system.den[0][0], x)


def dense_peaks(num, den, delay, gains, structure, tf, omega=None):
    """``(max |S|, max |T|)`` of the continuous loop on a dense grid (a lower bound, good to
    about 1e-8 relative for these loops), with the exact dead time."""
    omega = np.logspace(-4, 4, 400001) / TS if omega is None else omega
    s = 1j * omega
    c = controller(*gains, structure, tf or 0.0)
    loop = _polyval(c, s) * _polyval(control.tf(num, den), s) * np.exp(-s * delay)
    return float(np.max(np.abs(1 / (1 + loop)))), float(np.max(np.abs(loop / (1 + loop))))


def test_mt_is_the_peak_of_a_dense_complementary_sensitivity():
    checked = [
        ("1/(s+1)^3", [1], [1, 3, 3, 1], 0.0, (4.0, 2.0, 3.0), "PID", None),
        ("1/(s+1)^3", [1], [1, 3, 3, 1], 0.0, (5.0, 3.0, 2.0), "PIDF", 0.1),
        *[loop for loop in LOOPS if loop[0] != "third-order PID"],
        ("delay PID", [1], [1, 2, 1], 0.5, (2.0, 1.0, 0.8), "PID", None),
    ]
    for loop in checked:
        result = _evaluate(loop)
        _, dense = dense_peaks(*loop[1:])
        assert result.mt >= dense * (1 - 1e-12), loop[0]
        assert result.mt == pytest.approx(dense, rel=1e-6), loop[0]


def test_sampled_mt_is_the_peak_on_the_unit_circle():
    h = TS / 20
    gains = (4.0, 2.0, 3.0)
    result = sj.evaluate("1/(s+1)^3", *gains, ts=TS, po=PO, sample_time=h)
    g = control.c2d(control.tf([1], [1, 3, 3, 1]), h, "zoh")
    c = sampled_controller(*gains, "PID", 0.0, h)
    z = np.exp(1j * np.linspace(1e-6, np.pi, 400001))
    loop = _polyval(c, z) * _polyval(g, z)
    dense = float(np.max(np.abs(loop / (1 + loop))))
    assert result.mt == pytest.approx(dense, rel=1e-6)


@pytest.mark.parametrize(
    "structure, gains, tf, want",
    [
        ("PIDF", (5.0, 3.0, 2.0), 0.1, 5.0 + 2.0 / 0.1),
        ("PIDF", (0.7, 0.2, 0.0), 0.4, 0.7),
        ("PI", (2.0, 1.0, 0.0), None, 2.0),
        ("PID", (2.0, 1.0, 0.5), None, math.inf),  # the ideal derivative
    ],
)
def test_noise_gain_is_kp_plus_kd_over_tf(structure, gains, tf, want):
    result = sj.evaluate("1/(s+1)^3", *gains, ts=TS, po=PO, structure=structure, tf=tf)
    assert result.noise_gain == want


def test_sampled_noise_gain_is_the_gain_at_the_nyquist_frequency():
    h = TS / 20
    for structure, gains, tf in (("PID", (2.0, 1.0, 0.5), 0.0), ("PIDF", (5.0, 3.0, 2.0), 0.1)):
        result = sj.evaluate(
            "1/(s+1)^3", *gains, ts=TS, po=PO, structure=structure, tf=tf or None, sample_time=h
        )
        c = sampled_controller(*gains, structure, tf, h)
        assert result.noise_gain == pytest.approx(abs(_polyval(c, -1.0)), rel=1e-12)


# --- statuses ----------------------------------------------------------------------------------


def test_a_limit_exceeded_by_more_than_one_percent_gets_its_status():
    gains, structure, tf = (5.0, 3.0, 2.0), "PIDF", 0.1
    free = sj.evaluate("1/(s+1)^3", *gains, ts=TS, po=PO, structure=structure, tf=tf)
    _, u, _ = responses([1], [1, 3, 3, 1], 0.0, gains, structure, tf, free.t)
    ms, mt = dense_peaks([1], [1, 3, 3, 1], 0.0, gains, structure, tf)
    figures = {
        "ms_max": (ms, sj.Status.MS_LIMIT_EXCEEDED),
        "mt_max": (mt, sj.Status.MT_LIMIT_EXCEEDED),
        "u_max": (np.max(np.abs(u)), sj.Status.U_LIMIT_EXCEEDED),
        "noise_max": (gains[0] + gains[2] / tf, sj.Status.NOISE_LIMIT_EXCEEDED),
    }
    for name, (value, status) in figures.items():
        for factor, want in ((1.0 / 1.02, status), (1.0 / 1.005, sj.Status.SUCCESSFUL)):
            result = sj.evaluate(
                "1/(s+1)^3",
                *gains,
                ts=TS,
                po=PO,
                structure=structure,
                tf=tf,
                **{name: value * factor},
            )
            assert result.status == want, (name, factor)
            assert getattr(result, name) == value * factor
    everything = {name: value / 1.02 for name, (value, _) in figures.items()}
    result = sj.evaluate(
        "1/(s+1)^3", *gains, ts=TS, po=PO, structure=structure, tf=tf, **everything
    )
    assert result.status == sj.Status.MS_LIMIT_EXCEEDED  # the order of Status.MS.. to NOISE..


def test_an_unstable_loop_is_reported_as_such_whatever_its_limits():
    result = sj.evaluate(
        "1/(s+1)^3",
        30.0,
        10.0,
        0.0,
        ts=TS,
        po=PO,
        structure="PIDF",
        tf=0.1,
        mt_max=1.2,
        u_max=1.0,
        noise_max=1.0,
        criterion="itae",
        load_weight=1.0,
    )
    assert not result.stable and result.status == sj.Status.NO_STABLE_SOLUTION
    assert not any(isinstance(v, float) and math.isnan(v) for v in result.to_dict().values())
    assert math.isfinite(result.objective) and math.isfinite(result.load_iae)


# --- the sampled controller --------------------------------------------------------------------

# (label, num, den, delay in samples, gains, structure, tf, h)
SAMPLED = [
    ("PID h=Ts/50", [1], [1, 3, 3, 1], 0, (2.87, 1.17, 2.62), "PID", 0.0, TS / 50),
    ("PIDF h=Ts/20", [1], [1, 3, 3, 1], 0, (2.0, 0.8, 1.5), "PIDF", 0.1, TS / 20),
    ("PID dead time 2h", [1], [1, 2, 1], 2, (1.5, 0.8, 0.4), "PID", 0.0, TS / 50),
    ("PI dead time 2h", [1], [1, 1], 2, (0.8, 1.0, 0.0), "PI", 0.0, TS / 20),
    ("PI biproper", [1, 0.5], [1, 1], 0, (0.5, 1.0, 0.0), "PI", 0.0, TS / 50),
]


@pytest.mark.parametrize("case", SAMPLED, ids=[c[0] for c in SAMPLED])
def test_sampled_responses_are_c2d_with_the_backward_euler_pid(case):
    _, num, den, periods, gains, structure, tf, h = case
    results = [
        sj.evaluate(
            (num, den),
            *gains,
            ts=TS,
            po=PO,
            structure=structure,
            tf=tf or None,
            delay=periods * h,
            sample_time=h,
            criterion=name,
        )
        for name in CRITERIA
    ]
    result = results[0]
    substeps = round(h / result.dt)
    assert substeps * result.dt == pytest.approx(h, rel=1e-12)
    steps = len(result.t) - 1
    y, u = sampled_response(num, den, periods, gains, structure, tf, h, substeps, steps)
    y_load, _ = sampled_response(num, den, periods, gains, structure, tf, h, substeps, steps, d=1)
    np.testing.assert_allclose(result.y, y, atol=1e-8)
    np.testing.assert_allclose(result.u, u, atol=1e-8)
    np.testing.assert_allclose(result.y_load, y_load, atol=1e-8)
    assert result.sample_time == h and result.delay == pytest.approx(periods * h)
    t = result.t
    for name, each in zip(CRITERIA, results, strict=True):
        assert each.objective == pytest.approx(criterion(name, t, eq3_target(t) - y), rel=1e-7)
    assert result.load_iae == pytest.approx(np.trapezoid(np.abs(y_load), t), rel=1e-7)
    assert result.peak_control == pytest.approx(np.max(np.abs(u)), rel=1e-7)


def _discrete_loop(num, den, periods, gains, structure, tf, h):
    plant = control.c2d(control.tf(num, den), h, "zoh")
    if periods:
        plant = plant * control.tf([1], [1] + [0] * periods, h)
    return control.feedback(sampled_controller(*gains, structure, tf, h) * plant, 1)


@pytest.mark.parametrize("case", SAMPLED, ids=[c[0] for c in SAMPLED])
def test_sampled_poles_are_the_discrete_closed_loops(case):
    _, num, den, periods, gains, structure, tf, h = case
    result = sj.evaluate(
        (num, den),
        *gains,
        ts=TS,
        po=PO,
        structure=structure,
        tf=tf or None,
        delay=periods * h,
        sample_time=h,
    )
    poles = control.poles(_discrete_loop(num, den, periods, gains, structure, tf, h))
    assert result.stable == bool(np.all(np.abs(poles) < 1.0))
    assert result.max_pole_real == pytest.approx(np.max(np.abs(poles)) - 1.0, abs=1e-9)


def test_stability_is_decided_on_the_discrete_loop():
    # PI on 1/(s+1) is stable for all positive gains in continuous time; sampled slowly, the
    # same gains are unstable
    gains = (6.0, 6.0, 0.0)
    continuous = sj.evaluate("1/(s+1)", *gains, ts=TS, po=PO, structure="PI")
    closed = control.feedback(controller(*gains, "PI") * control.tf([1], [1, 1]), 1)
    assert continuous.stable and np.all(control.poles(closed).real < 0)
    for h, stable in ((TS / 50, True), (TS / 20, True), (TS / 8, False)):
        result = sj.evaluate("1/(s+1)", *gains, ts=TS, po=PO, structure="PI", sample_time=h)
        poles = control.poles(_discrete_loop([1], [1, 1], 0, gains, "PI", 0.0, h))
        assert bool(np.all(np.abs(poles) < 1.0)) == stable == result.stable, h
        np.testing.assert_allclose(
            np.sort_complex(result.poles), np.sort_complex(poles), rtol=1e-9, atol=1e-12
        )
    assert result.status == sj.Status.NO_STABLE_SOLUTION and math.isinf(result.settling_time)


@pytest.mark.parametrize("case", SAMPLED[:4], ids=[c[0] for c in SAMPLED[:4]])
def test_sampled_controller_is_matlabs_backward_euler_pid(case):
    _, num, den, periods, gains, structure, tf, h = case
    result = sj.evaluate(
        (num, den),
        *gains,
        ts=TS,
        po=PO,
        structure=structure,
        tf=tf or None,
        delay=periods * h,
        sample_time=h,
    )
    got = result.controller()
    want = sampled_controller(*gains, structure, tf, h)  # Kp + Ki h z/(z-1) + Kd/(Tf + h z/(z-1))
    assert isinstance(got, control.TransferFunction) and got.dt == h
    assert result.reference_controller().dt == h
    z = np.exp(1j * np.linspace(0.01, np.pi, 17))
    np.testing.assert_allclose(_at(got, z), _at(want, z), rtol=1e-12)
    scale = got.den[0][0][0]
    np.testing.assert_allclose(got.num[0][0] / scale, want.num[0][0] / want.den[0][0][0])
    np.testing.assert_allclose(got.den[0][0] / scale, want.den[0][0] / want.den[0][0][0])


# --- a tuned family: every figure against python-control (from tests/test_api.py) ---------------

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


def test_final_values_are_python_controls_dc_gains_lane_by_lane():
    # the step figures' final value, G F/(1 + G C) at s -> 0, for the lanes of a chunk at once:
    # integral action (1), none (a P or PD loop), 2-DOF weights, an integrating plant, sampled
    from sostiae_jax.frequency import loop_of_cases
    from sostiae_jax.report import _final_values

    rows = [  # plant, structure, gains, tf, b, c, sample time
        ("1/(s+1)^3", "PID", (2.0, 1.0, 0.5), None, 1.0, 1.0, None),
        ("1/(s+1)^3", "PID", (2.0, 0.0, 0.5), None, 1.0, 1.0, None),
        ("2/(3*s+1)", "PIDF", (1.5, 0.0, 0.3), 0.1, 0.5, 0.0, None),
        ("1/(s*(s+1))", "PI", (0.8, 0.0, 0.0), None, 1.0, 1.0, None),
        ("1/(s+1)^2", "PI", (1.2, 0.0, 0.0), None, 1.0, 1.0, TS / 20),
        ("1/(s+1)^2", "PIDF", (1.2, 0.7, 0.2), 0.1, 1.0, 1.0, TS / 20),
        ("1/(s+1)^2", "PIDF", (1.2, 0.0, 0.2), 0.1, 0.5, 0.0, TS / 20),
        ("exp(-0.5*s)/(s+1)^2", "PID", (0.9, 0.0, 0.3), None, 1.0, 1.0, None),  # dead time:
        ("exp(-0.5*s)/(s+1)^2", "PI", (0.9, 0.0, 0.0), None, 1.0, 1.0, TS / 20),  # no DC effect
    ]
    cases = [
        sj.make_case(
            plant,
            TS,
            PO,
            structure,
            tf=tf,
            setpoint_weight=b,
            derivative_weight=c,
            sample_time=h,
        )
        for plant, structure, _, tf, b, c, h in rows
    ]
    gains = np.array([row[2] for row in rows])
    got = _final_values(cases, loop_of_cases(cases, gains).law)
    for value, case, (_, structure, lane_gains, tf, b, c, h) in zip(got, cases, rows, strict=True):
        num, den = case.plant.num, case.plant.den  # (without the dead time: the same DC gain)
        if h and b == c == 1.0:
            plant = control.c2d(control.tf(num, den), h, "zoh")
            loop = control.feedback(plant * sampled_controller(*lane_gains, structure, tf, h), 1)
            want = control.dcgain(loop)
        elif h:  # 2-DOF (Ki = 0 here): G F / (1 + G C) from the parts' DC gains
            kp, ki, kd = lane_gains
            z = control.tf([1, 0], [1], h)
            part = b * kp + ki * h * z / (z - 1) + c * kd / (tf + h * z / (z - 1))
            g0 = control.dcgain(control.c2d(control.tf(num, den), h, "zoh"))
            c0 = control.dcgain(sampled_controller(*lane_gains, structure, tf, h))
            want = g0 * control.dcgain(part) / (1.0 + g0 * c0)
        else:
            want = control.dcgain(closed_loops(num, den, lane_gains, structure, tf or 0.0, b, c)[0])
        assert value == pytest.approx(float(np.real(want)), rel=1e-7)
    assert got[0] == pytest.approx(1.0) and got[1] != pytest.approx(1.0)
    # a lane whose loop gives no finite value (non-finite gains) reports 1, the setpoint
    lost = _final_values(cases[:2], loop_of_cases(cases[:2], np.array([[np.nan] * 3] * 2)).law)
    np.testing.assert_array_equal(lost, [1.0, 1.0])
