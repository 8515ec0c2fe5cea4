"""Robustness figures and the exact-delay Nyquist test vs analytic values and python-control."""

import math

import control
import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax.robustness import margins, nyquist_stable


def test_margins_of_a_delay_loop_match_the_analytic_values():
    # C = 0.5 + 0.5/s on e^{-s}/(s+1): L = 0.5 e^{-s}/s, so w_gc = 0.5, PM = 90 deg - 0.5 rad,
    # the phase is -180 deg at w = pi/2 where |L| = 1/pi, and the delay margin is PM / w_gc.
    plant = sj.as_plant("exp(-s)/(s+1)")
    m = margins(plant, 0.5, 0.5, 0.0, "PI", 0.0, ts=6.0)
    assert m.gain_crossover == pytest.approx(0.5, rel=1e-4)
    assert m.phase_margin == pytest.approx(90.0 - math.degrees(0.5), abs=0.01)
    assert m.phase_crossover == pytest.approx(math.pi / 2, rel=1e-4)
    assert m.gain_margin == pytest.approx(math.pi, rel=1e-4)
    assert m.delay_margin == pytest.approx((math.pi / 2 - 0.5) / 0.5, rel=1e-4)
    # |S| = |1/(1 + 0.5 e^{-jw}/(jw))| peaks at 1.5905 (dense independent evaluation)
    w = np.linspace(0.01, 10, 200001)
    assert m.ms == pytest.approx(
        np.max(np.abs(1 / (1 + 0.5 * np.exp(-1j * w) / (1j * w)))), rel=1e-3
    )


@pytest.mark.parametrize(
    "text, gains, structure",
    [
        ("1/(s+1)^3", (2.8653, 1.1718, 2.6221), "PID"),
        ("(1-0.5*s)/(s+1)^3", (0.4, 0.3, 0.0), "PI"),
        ("1/(s*(s+1))", (0.5, 0.05, 0.8), "PIDF"),
    ],
)
def test_margins_match_python_control_without_delay(text, gains, structure):
    plant = sj.as_plant(text)
    m = margins(plant, *gains, structure, 0.2, ts=2.5)
    loop = sj.controller_tf(*gains, structure, 0.2) * plant.tf()
    gm, pm, sm, wpc, wgc, _ = control.stability_margins(loop)
    assert m.phase_margin == pytest.approx(pm, abs=0.05)
    assert m.ms == pytest.approx(1.0 / sm, rel=2e-3)
    if math.isfinite(gm):
        assert m.gain_margin == pytest.approx(gm, rel=1e-3)


@pytest.mark.parametrize(
    "text, kp, ki, stable",
    [
        ("1/(s+1)^3", 7.9, 0.0, True),  # critical gain 8
        ("1/(s+1)^3", 8.1, 0.0, False),
        ("exp(-s)/(s+1)", 2.0, 0.1, True),
        ("exp(-s)/(s+1)", 2.4, 0.01, False),  # P critical gain of e^{-s}/(s+1) is 2.26
        ("exp(-2*s)/((s-0.1)*(s+1))", 0.3, 0.0, True),  # open-loop unstable plant with delay
        ("exp(-2*s)/((s-0.1)*(s+1))", 0.05, 0.0, False),
    ],
)
def test_nyquist_decides_stability_on_the_exact_delay(text, kp, ki, stable):
    assert nyquist_stable(sj.as_plant(text), kp, ki, 0.0, "PI", 0.0, ts=5.0) is stable


def test_ms_limit_is_enforced_on_astroms_benchmark(paper_numbers):
    # unconstrained, Ts = 8.12 s and PO = 8.8 % give Astrom's published PI gains (Ms 1.69);
    # with ms_max = 1.6 the tuner trades a little IAE for Ms <= 1.6 (within 1 %)
    astrom = paper_numbers["astrom_comparison_pi_on_1_over_(s+1)^3"]["rows"][0]
    free = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI")
    assert free.kp == pytest.approx(astrom["kp"], rel=0.01)
    assert free.ki == pytest.approx(astrom["ki"], rel=0.01)
    assert free.ms > 1.6
    limited = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI", ms_max=1.6)
    assert limited.ms <= 1.6 * 1.01 and limited.status == sj.Status.SUCCESSFUL
    assert limited.iae < 1.05 * free.iae
    w = np.logspace(-3, 3, 100001)
    s = 1j * w
    loop = (limited.kp + limited.ki / s) / (s + 1) ** 3
    assert np.max(np.abs(1 / (1 + loop))) <= 1.6 * 1.01


def test_ms_max_is_validated():
    with pytest.raises(ValueError, match="ms_max"):
        sj.tune("1/(s+1)^3", 8.0, 5.0, "PI", ms_max=0.9)


@pytest.mark.parametrize(
    "structure, gains, tf",
    [("PI", (0.5, 0.3, 0.0), 0.0), ("PIDF", (2.6, 1.1, 2.4), 0.1)],
)
def test_control_effort_matches_python_control(structure, gains, tf):
    result = sj.evaluate(([1], [1, 3, 3, 1]), *gains, ts=2.5, po=1.0, structure=structure, tf=tf)
    controller = sj.controller_tf(*gains, structure, tf)
    _, u = control.step_response(
        control.feedback(controller, control.tf([1], [1, 3, 3, 1])), result.t
    )
    assert result.peak_control == pytest.approx(np.max(np.abs(u)), rel=1e-3)
    assert result.control_variation == pytest.approx(np.sum(np.abs(np.diff(u))), rel=1e-3)


def test_ideal_pid_effort_excludes_the_impulse():
    # after t = 0, u = Kp e + Ki int e + Kd de/dt; on a relative-degree-3 plant e(0+) = 1 and
    # de/dt(0+) = -C A B Kd = 0, so u(0+) = Kp, and the impulse Kd delta(t) is left out
    result = sj.evaluate(([1], [1, 3, 3, 1]), 2.8653, 1.1718, 2.6221, ts=2.5, po=1.0)
    assert math.isfinite(result.peak_control) and result.peak_control < 10.0
    assert result.peak_control >= 0.99 * 2.8653
