"""The batched frequency figures vs analytic values, python-control and dense NumPy evaluations.

Controllers are built here with python-control arithmetic (the continuous laws, and the
backward-Euler sampled law ``Kp + Ki h z/(z-1) + Kd/(Tf + h z/(z-1))``), independently of
``sostiae_jax.controller``; sampled plants come from ``control.c2d(G, h, 'zoh')``.
"""

import math
import warnings

import control
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from sostiae_jax import frequency, margins, nyquist
from sostiae_jax.controller import structure_flags
from sostiae_jax.plant import as_plant

S = control.tf("s")


def _loop(cases, b=1.0, c=1.0):
    """One batched loop for ``(plant, structure, (kp, ki, kd), tf, h)`` cases."""
    plants = [as_plant(case[0]) for case in cases]
    gains = np.array([case[2] for case in cases], dtype=float)
    flags = np.array([structure_flags(case[1]) for case in cases])
    tf = np.array([case[3] for case in cases], dtype=float)
    h = np.array([case[4] for case in cases], dtype=float)
    law = frequency.controller_laws(gains, flags[:, 0], flags[:, 1], tf, h, b, c)
    return frequency.loop_frequency(plants, law, h)


def _controller(structure, gains, tf, h):
    """C(s) or the backward-Euler C(z), by python-control arithmetic."""
    kp, ki, kd = gains
    if not h:
        value = kp + (ki / S if ki else 0)
        if structure == "PID":
            value = value + kd * S
        elif structure == "PIDF":
            value = value + kd * S / (tf * S + 1)
        return value
    z = control.tf([1, 0], [1], h)
    integrator = h * z / (z - 1)
    value = kp + ki * integrator
    if structure in ("PID", "PIDF"):
        value = value + kd / ((tf if structure == "PIDF" else 0.0) + integrator)
    return control.minreal(value, verbose=False)


def _reference_loop(case):
    """``(L as a control.TransferFunction, delay)``: the rational loop and its pure delay."""
    text, structure, gains, tf, h = case
    plant = as_plant(text)
    if not h:
        return _controller(structure, gains, tf, 0.0) * plant.tf(), plant.delay
    m = int(round(plant.delay / h))
    shift = control.tf([1], [1] + [0] * m, h)
    return _controller(structure, gains, tf, h) * control.c2d(plant.tf(), h, "zoh") * shift, 0.0


def _dense_peak(func, lo, hi):
    """max of ``func`` over ``[lo, hi]`` (rad/s): 1e5 log-spaced points, then 1e5 more around
    the best one."""
    w = np.logspace(np.log10(lo), np.log10(hi), 100_001)
    k = int(np.argmax(func(w)))
    fine = np.linspace(w[max(k - 1, 0)], w[min(k + 1, w.size - 1)], 100_001)
    return float(np.max(func(fine)))


TS = 2.5
CONTINUOUS = [
    ("1/(s+1)^3", "PID", (2.8653, 1.1718, 2.6221), 0.0, 0.0),
    ("(1-0.5*s)/(s+1)^3", "PI", (0.4, 0.3, 0.0), 0.0, 0.0),  # non-minimum phase
    ("1/(s*(s+1))", "PIDF", (0.5, 0.05, 0.8), 0.2, 0.0),  # integrating
    ("1/(s+1)^3", "PIDF", (1.0, 0.5, 0.5), 0.1, 0.0),
    ("1/((s+1)*(s^2+0.02*s+1))", "PI", (0.01, 0.01, 0.0), 0.0, 0.0),  # sharp Ms peak
    ("1/(s^2+0.02*s+1)", "PI", (0.2, 0.3, 0.0), 0.0, 0.0),  # unstable loop, PM < 0
    ("(s+2)/(s+1)^2", "PIDF", (1.5, 0.8, 0.3), 0.05, 0.0),
]
SAMPLED = [
    ("1/(s+1)^3", "PI", (0.5, 0.3, 0.0), 0.0, 0.1),
    ("1/(s+1)^3", "PIDF", (1.0, 0.5, 0.5), 0.2, 0.05),
    ("1/(s*(s+1))", "PID", (0.5, 0.05, 0.8), 0.0, 0.1),
    ("exp(-0.3*s)/(s+1)^2", "PI", (0.8, 0.4, 0.0), 0.0, 0.1),  # 3 samples of dead time
]


def _limits(loop_tf):
    """``L(0)`` and ``L(inf)`` of a continuous rational loop (``inf`` at a pole)."""
    num, den = np.trim_zeros(loop_tf.num[0][0], "f"), np.trim_zeros(loop_tf.den[0][0], "f")
    at_zero = num[-1] / den[-1] if den[-1] != 0 else math.inf
    at_inf = num[0] / den[0] if len(num) == len(den) else 0.0
    return at_zero, at_inf


def _sup_limits(loop_tf):
    """``(|S|, |T|)`` limits at 0 and infinity, the values the span's ends tend to."""
    s_values, t_values = [], []
    for value in _limits(loop_tf):
        if math.isinf(value):
            s_values.append(0.0), t_values.append(1.0)
        else:
            s_values.append(1 / abs(1 + value)), t_values.append(abs(value) / abs(1 + value))
    return max(s_values), max(t_values)


def _check_against_control(case, m, index):
    loop_tf, delay = _reference_loop(case)
    assert delay == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, sm, wpc, wgc, _ = control.stability_margins(loop_tf, method="poly")
    assert m.phase_margin[index] == pytest.approx(pm, abs=1e-10)
    assert m.gain_crossover[index] == pytest.approx(wgc, rel=1e-11)
    # control's sm is the nearest interior approach to -1; Ms is the sup, limits included
    assert m.ms[index] == pytest.approx(max(1.0 / sm, _sup_limits(loop_tf)[0]), rel=1e-11)
    if math.isfinite(gm):
        assert m.gain_margin[index] == pytest.approx(gm, rel=1e-11)
        assert m.phase_crossover[index] == pytest.approx(wpc, rel=1e-11)
    else:
        assert m.gain_margin[index] == math.inf and m.phase_crossover[index] == math.inf
    assert m.delay_margin[index] == pytest.approx(max(math.radians(pm), 0.0) / wgc, rel=1e-11)


def test_margins_of_a_delay_loop_match_the_analytic_values():
    # C = 0.5 + 0.5/s on e^{-s}/(s+1): L = 0.5 e^{-s}/s, so w_gc = 0.5, PM = 90 deg - 0.5 rad,
    # the phase is -180 deg at w = pi/2 where |L| = 1/pi, and the delay margin is PM / w_gc.
    loop = _loop([("exp(-s)/(s+1)", "PI", (0.5, 0.5, 0.0), 0.0, 0.0)])
    m = margins.margins(loop, 6.0)
    assert m.gain_crossover[0] == pytest.approx(0.5, rel=1e-12)
    assert m.phase_margin[0] == pytest.approx(90.0 - math.degrees(0.5), abs=1e-10)
    assert m.phase_crossover[0] == pytest.approx(math.pi / 2, rel=1e-12)
    assert m.gain_margin[0] == pytest.approx(math.pi, rel=1e-12)
    assert m.delay_margin[0] == pytest.approx((math.pi / 2 - 0.5) / 0.5, rel=1e-12)

    def loop_value(w):
        return 0.5 * np.exp(-1j * w) / (1j * w)

    span = (1e-3 / 6.0, 1e3 / 6.0)
    assert m.ms[0] == pytest.approx(
        _dense_peak(lambda w: np.abs(1 / (1 + loop_value(w))), *span), rel=1e-10
    )
    assert m.mt[0] == pytest.approx(
        _dense_peak(lambda w: np.abs(loop_value(w) / (1 + loop_value(w))), *span), rel=1e-10
    )


@pytest.mark.parametrize("index", range(len(CONTINUOUS)))
def test_continuous_margins_match_python_control(index):
    case = CONTINUOUS[index]
    m = margins.margins(_loop([case]), TS)
    _check_against_control(case, m, 0)
    loop_tf, _ = _reference_loop(case)

    def t_magnitude(w):
        value = loop_tf(1j * w)
        return np.abs(value / (1 + value))

    dense = max(_dense_peak(t_magnitude, 1e-3 / TS, 1e3 / TS), _sup_limits(loop_tf)[1])
    assert m.mt[0] == pytest.approx(dense, rel=1e-9)


def test_the_sharp_ms_peak_needs_the_refinement():
    case = CONTINUOUS[4]
    loop = _loop([case])
    _, _, sm, *_ = control.stability_margins(_reference_loop(case)[0])
    on_grid = np.max(np.abs(frequency.sensitivity(loop, frequency.frequency_grid(TS))))
    assert abs(on_grid * sm - 1.0) > 1e-2  # the lattice alone misses the peak by > 1 %
    for points in (25, 100, 400):
        m = margins.margins(loop, TS, points_per_decade=points)
        assert m.ms[0] == pytest.approx(1.0 / sm, rel=1e-10)


def test_margins_do_not_depend_on_the_two_dof_weights():
    one = margins.margins(_loop(CONTINUOUS + SAMPLED), TS)
    two = margins.margins(_loop(CONTINUOUS + SAMPLED, b=0.4, c=0.0), TS)
    for name in one._fields:
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name), err_msg=name)


def _zoh_reference(case):
    """``L(w)`` of a sampled case from its own ZOH: ``scipy.linalg.expm`` of
    ``[[A, B], [0, 0]] h`` on python-control's realisation, ``Cp (zI - Phi)^{-1} Gamma + Dp``
    by a linear solve (accurate where the z-polynomials of ``c2d`` cancel, at ``w h << 1``)."""
    text, structure, gains, tf, h = case
    plant = as_plant(text)
    realisation = control.ss(plant.tf())
    a, b, c, d = (
        np.asarray(x) for x in (realisation.A, realisation.B, realisation.C, realisation.D)
    )
    n = a.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n], block[:n, n:] = a * h, b * h
    e = scipy.linalg.expm(block)
    phi, gamma = e[:n, :n], e[:n, n:]
    m = int(round(plant.delay / h))
    kp, ki, kd = gains
    filter_tf = tf if structure == "PIDF" else 0.0

    def value(w):
        z = np.exp(1j * w * h)
        integrator = h * z / (z - 1)
        law = kp + ki * integrator + (kd / (filter_tf + integrator) if structure != "PI" else 0)
        g = (c @ np.linalg.solve(z * np.eye(n) - phi, gamma) + d)[0, 0]
        return law * g * z ** (-m)

    return value


@pytest.mark.parametrize("index", range(len(SAMPLED)))
def test_sampled_margins_match_an_independent_zoh_and_python_control(index):
    case = SAMPLED[index]
    h = case[4]
    m = margins.margins(_loop([case]), TS)
    value = _zoh_reference(case)
    # brentq on the independent ZOH loop, started at the refined crossings
    w_gc = scipy.optimize.brentq(
        lambda w: abs(value(w)) - 1,
        0.9 * m.gain_crossover[0],
        1.1 * m.gain_crossover[0],
        xtol=1e-15,
    )
    w_pc = scipy.optimize.brentq(
        lambda w: value(w).imag,
        0.99 * m.phase_crossover[0],
        1.01 * m.phase_crossover[0],
        xtol=1e-15,
    )
    assert m.gain_crossover[0] == pytest.approx(w_gc, rel=1e-11)
    assert m.phase_margin[0] == pytest.approx(
        np.remainder(np.degrees(np.angle(value(w_gc))), 360) - 180, abs=1e-9
    )
    assert m.phase_crossover[0] == pytest.approx(w_pc, rel=1e-11)
    assert m.gain_margin[0] == pytest.approx(1 / abs(value(w_pc)), rel=1e-11)
    # python-control on C_d * c2d(G, h, 'zoh'): its default method falls back to frequency
    # data here ('poly' on these z-polynomials is off by up to 1.4 deg); it agrees to ~1e-8
    loop_tf, _ = _reference_loop(case)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, sm, wpc, wgc, _ = control.stability_margins(loop_tf)
    assert m.phase_margin[0] == pytest.approx(pm, abs=1e-5)
    assert m.gain_crossover[0] == pytest.approx(wgc, rel=1e-7)
    assert m.gain_margin[0] == pytest.approx(gm, rel=1e-7)
    assert m.phase_crossover[0] == pytest.approx(wpc, rel=1e-7)
    assert m.ms[0] == pytest.approx(1.0 / sm, rel=1e-7)

    def s_and_t(w):
        v = np.array([value(x) for x in np.atleast_1d(w)])
        return np.abs(1 / (1 + v)), np.abs(v / (1 + v))

    for peak, kind in ((m.ms, 0), (m.mt, 1)):
        coarse = np.linspace(1e-3 / TS, math.pi / h, 20_001)
        k = int(np.argmax(s_and_t(coarse)[kind]))
        fine = np.linspace(coarse[max(k - 1, 0)], coarse[min(k + 1, coarse.size - 1)], 2_001)
        dense = float(np.max(s_and_t(fine)[kind]))
        assert peak[0] == pytest.approx(max(dense, 1.0 if kind else 0.0), rel=1e-9)


def test_sampled_loop_response_matches_an_independent_zoh_and_c2d():
    loop = _loop(SAMPLED)
    omega = np.tile(np.array([0.01, 0.3, 2.0, 20.0, 31.0]), (len(SAMPLED), 1))
    values = frequency.loop_response(loop, omega)
    for k, case in enumerate(SAMPLED):
        reference = _zoh_reference(case)
        expected = np.array([reference(w) for w in omega[k]])
        np.testing.assert_allclose(values[k], expected, rtol=1e-11)
        loop_tf, _ = _reference_loop(case)  # c2d's z-polynomials: ~1e-7 at w h = 1e-3
        np.testing.assert_allclose(values[k], loop_tf(np.exp(1j * omega[k] * case[4])), rtol=1e-6)


def test_continuous_responses_match_numpy():
    loop = _loop([("exp(-0.5*s)*(1-s)/(s+1)^3", "PIDF", (1.2, 0.4, 0.3), 0.1, 0.0)])
    w = np.array([[0.05, 0.7, 3.0, 40.0]])
    s = 1j * w
    expected = (1.2 + 0.4 / s + 0.3 * s / (0.1 * s + 1)) * (1 - s) / (s + 1) ** 3 * np.exp(-0.5 * s)
    np.testing.assert_allclose(frequency.loop_response(loop, w), expected, rtol=1e-12)
    np.testing.assert_allclose(frequency.sensitivity(loop, w), 1 / (1 + expected), rtol=1e-12)
    np.testing.assert_allclose(
        frequency.complementary_sensitivity(loop, w), expected / (1 + expected), rtol=1e-12
    )
    np.testing.assert_allclose(frequency.loop_at(loop, s + 0.1), frequency.loop_at(loop, s + 0.1))


def test_a_negative_static_gain_is_a_phase_crossover_at_zero():
    # P control of -1/(s+1)^2: L(0) = -0.5 lies on the negative real axis (control counts it)
    case = ("-1/(s+1)^2", "PI", (0.5, 0.0, 0.0), 0.0, 0.0)
    m = margins.margins(_loop([case]), TS)
    gm, _, _, wpc, _, _ = control.stability_margins(_reference_loop(case)[0])
    assert (m.gain_margin[0], m.phase_crossover[0]) == pytest.approx((gm, wpc))
    assert m.gain_margin[0] == pytest.approx(2.0) and m.gain_crossover[0] == math.inf


NYQUIST = [
    ("1/(s+1)^3", 7.9, 0.0, True),  # critical gain 8
    ("1/(s+1)^3", 8.1, 0.0, False),
    ("exp(-s)/(s+1)", 2.0, 0.1, True),
    ("exp(-s)/(s+1)", 2.4, 0.01, False),  # P critical gain of e^{-s}/(s+1) is 2.26
    ("exp(-2*s)/((s-0.1)*(s+1))", 0.3, 0.0, True),  # open-loop unstable plant with delay
    ("exp(-2*s)/((s-0.1)*(s+1))", 0.05, 0.0, False),
]


def test_nyquist_decides_stability_on_the_exact_delay_in_one_call():
    cases = [(text, "PI", (kp, ki, 0.0), 0.0, 0.0) for text, kp, ki, _ in NYQUIST]
    result = nyquist.nyquist_stable(_loop(cases), 5.0)
    assert result.conclusive.all()
    assert result.stable.tolist() == [case[3] for case in NYQUIST]
    assert result.open_loop_poles.tolist() == [0, 0, 0, 0, 1, 1]


def test_nyquist_counts_match_the_closed_loop_poles_without_delay():
    cases = [
        ("1/(s^2+1)", "PI", (0.5, 0.2, 0.0), 0.0, 0.0),  # undamped plant poles on the axis
        ("1/s^2", "PID", (1.0, 0.1, 2.0), 0.0, 0.0),
        ("1/((s-1)*(s+2))", "PIDF", (4.0, 1.0, 0.5), 0.05, 0.0),
        ("(s+2)/(s+1)", "PI", (1.0, 1.0, 0.0), 0.0, 0.0),  # biproper
    ] + CONTINUOUS
    result = nyquist.nyquist_stable(_loop(cases), TS)
    assert result.conclusive.all()
    for k, case in enumerate(cases):
        loop_tf, _ = _reference_loop(case)
        poles = control.poles(control.feedback(loop_tf, 1))
        assert result.unstable_poles[k] == int(np.sum(poles.real > 1e-7 / TS)), case


def test_nyquist_is_inconclusive_where_documented():
    cases = [
        ("exp(-0.1*s)*(s+2)/(s+1)", "PI", (1.0, 1.0, 0.0), 0.0, 0.0),  # neutral: L(inf) != 0
        ("1/(s+1)^3", "PI", (0.5, 0.3, 0.0), 0.0, 0.1),  # sampled
        ("(s+2)/(s+1)", "PID", (1.0, 1.0, 0.5), 0.0, 0.0),  # improper
        ("1/(s+1)^3", "PI", (8.0, 0.0, 0.0), 0.0, 0.0),  # a closed-loop pair on the axis
    ]
    result = nyquist.nyquist_stable(_loop(cases), TS)
    assert not result.conclusive.any() and not result.stable.any()
    assert result.unstable_poles.tolist() == [-1] * len(cases)


def test_a_mixed_batch_gives_what_each_case_gives_alone():
    delayed = [
        ("exp(-s)/(s+1)", "PI", (0.5, 0.5, 0.0), 0.0, 0.0),
        ("exp(-0.3*s)/(s+1)", "PID", (0.6, 0.4, 0.9), 0.0, 0.0),  # biproper with a delay
        ("exp(-5*s)/(s+1)^2", "PIDF", (0.3, 0.08, 0.5), 0.1, 0.0),
    ]
    nyquist_cases = [(text, "PI", (kp, ki, 0.0), 0.0, 0.0) for text, kp, ki, _ in NYQUIST]
    cases = CONTINUOUS + SAMPLED + delayed + nyquist_cases
    ts = np.linspace(2.0, 6.0, len(cases))
    together = margins.margins(_loop(cases), ts)
    stable_together = nyquist.nyquist_stable(_loop(cases), ts)
    for k, case in enumerate(cases):
        alone = margins.margins(_loop([case]), ts[k])
        for name in together._fields:
            np.testing.assert_allclose(
                getattr(together, name)[k], getattr(alone, name)[0], rtol=1e-12, err_msg=name
            )
        stable_alone = nyquist.nyquist_stable(_loop([case]), ts[k])
        for name in stable_together._fields:
            assert getattr(stable_together, name)[k] == getattr(stable_alone, name)[0], name


def test_a_biproper_delay_loop_has_its_peaks_at_infinity():
    # |L| -> r = 0.9 as w -> inf while e^{-0.3 s} turns: |S| peaks once per turn, growing
    # towards 1/(1 - r), and |T| towards r/(1 - r)
    m = margins.margins(_loop([("exp(-0.3*s)/(s+1)", "PID", (0.6, 0.4, 0.9), 0.0, 0.0)]), TS)
    assert m.ms[0] == pytest.approx(1 / (1 - 0.9), rel=1e-12) and m.ms_frequency[0] == math.inf
    assert m.mt[0] == pytest.approx(0.9 / (1 - 0.9), rel=1e-12) and m.mt_frequency[0] == math.inf


def test_peaks_where_the_delay_turns_faster_than_the_lattice():
    # a resonance at 8 rad/s behind 10 s of dead time: the delay turns by 1.8 rad per lattice
    # step there, and |S|, |T| peak where L e^{-j w 10} passes -|L|
    case = ("exp(-10*s)*64/(s^2+1.6*s+64)", "PI", (0.13, 0.01, 0.0), 0.0, 0.0)
    m = margins.margins(_loop([case]), TS)
    loop_tf, delay = _reference_loop(case)

    def value(w):
        return loop_tf(1j * w) * np.exp(-1j * w * delay)

    w = np.linspace(4.0, 12.0, 1_000_001)
    for peak, measure in (
        (m.ms, lambda v: 1 / np.abs(1 + v)),
        (m.mt, lambda v: np.abs(v / (1 + v))),
    ):
        dense = measure(value(w))
        k = int(np.argmax(dense))
        fine = np.linspace(w[k - 1], w[k + 1], 100_001)
        assert peak[0] == pytest.approx(float(np.max(measure(value(fine)))), rel=1e-10)


def test_the_grids_are_one_lattice():
    ts = np.array([1.0, 4.0])
    margins_grid = frequency.frequency_grid(ts)
    nyquist_grid = frequency.frequency_grid(ts, low=-9.0, high=5.0)
    penalty = frequency.penalty_grid(ts, 101)
    assert margins_grid.shape == (2, 6 * frequency.POINTS_PER_DECADE + 1)
    assert np.isin(margins_grid, nyquist_grid).all()
    assert np.isin(penalty, margins_grid).all()
    assert penalty.shape == (2, 101)
    assert penalty[0, 0] == pytest.approx(1e-2) and penalty[0, -1] == pytest.approx(1e2)
    np.testing.assert_allclose(margins_grid[1], margins_grid[0] / 4.0, rtol=1e-15)
    assert frequency.penalty_grid(ts, 150).shape[1] <= 150


def test_case_conveniences_give_the_batched_figures():
    from types import SimpleNamespace

    def case(text, structure, tf, h, b=1.0, c=1.0):
        return SimpleNamespace(
            plant=as_plant(text),
            structure=structure,
            tf=tf,
            ts=TS,
            sample_time=h,
            setpoint_weight=b,
            derivative_weight=c,
        )

    cases = [
        case("exp(-s)/(s+1)", "PI", 0.0, None),
        case("1/(s+1)^3", "PIDF", 0.2, 0.05, b=0.5, c=0.0),
        case("exp(-0.1*s)*(s+2)/(s+1)", "PI", 0.0, None),
    ]
    gains = np.array([[0.5, 0.5, 0.0], [1.0, 0.5, 0.5], [1.0, 1.0, 0.0]])
    together = margins.margins_of_cases(cases, gains)
    expected = margins.margins(
        _loop([("exp(-s)/(s+1)", "PI", (0.5, 0.5, 0.0), 0.0, 0.0), SAMPLED[1]]), TS
    )
    for name in together._fields:
        np.testing.assert_array_equal(getattr(together, name)[:2], getattr(expected, name))
    one = margins.case_margins(cases[0], gains[0])
    assert isinstance(one.ms, float) and one.gain_margin == pytest.approx(math.pi, rel=1e-12)
    decisions = [nyquist.case_nyquist_stable(c, g) for c, g in zip(cases, gains, strict=True)]
    assert decisions == [True, None, None]  # stable; sampled; neutral (biproper with a delay)


def test_zero_and_non_finite_gains_give_inf_never_nan():
    cases = [
        ("1/(s+1)^3", "PI", (0.0, 0.0, 0.0), 0.0, 0.0),
        ("1/(s+1)^3", "PI", (math.nan, 0.1, 0.0), 0.0, 0.0),
        ("exp(-s)/(s+1)", "PI", (math.inf, 0.0, 0.0), 0.0, 0.0),
        ("1/(s+1)^3", "PI", (math.nan, 0.0, 0.0), 0.0, 0.1),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = margins.margins(_loop(cases), TS)
        result = nyquist.nyquist_stable(_loop(cases), TS)
    # no control at all: no crossing, |S| = 1 and |T| = 0 everywhere
    assert (m.gain_margin[0], m.phase_margin[0], m.ms[0], m.mt[0]) == (math.inf, math.inf, 1, 0)
    for name in m._fields:
        assert np.all(getattr(m, name)[1:] == math.inf), name
    assert result.conclusive.tolist() == [True, False, False, False]


def test_the_grid_refinement_merges_its_points_into_each_row_in_order():
    # only the rows given new points are re-sorted (margins._refine_grid): every row comes out
    # sorted, with the lattice and the new points in it, and the right R at each point
    loop = _loop(CONTINUOUS + SAMPLED)
    omega, valid, _ = margins._margin_grid(
        loop, TS, frequency.POINTS_PER_DECADE, *frequency.MARGIN_DECADES
    )
    rational = frequency._rational(loop, omega)
    merged, merged_valid, merged_r = margins._refine_grid(loop, omega, valid, rational)
    grown = [row for row in range(loop.batch) if merged_valid[row].sum() > valid[row].sum()]
    assert 0 < len(grown) < loop.batch  # some rows refined, some not
    for row in range(loop.batch):
        points = merged[row][merged_valid[row]]
        assert np.all(np.diff(points) > 0), row
        assert set(omega[row][valid[row]]) <= set(points), row
        assert np.all(merged[row][~merged_valid[row]] == omega[row, -1]), row  # padding last
        assert np.flatnonzero(~merged_valid[row]).min(initial=merged.shape[1]) >= points.size
        expected = frequency._rational(frequency._subset(loop, np.array([row])), points[None])
        np.testing.assert_allclose(merged_r[row][merged_valid[row]], expected[0], rtol=1e-13)
