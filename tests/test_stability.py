"""The host eigenvalue checks against python-control's closed loops.

Expected poles are the eigenvalues of ``control.feedback`` of python-control series
interconnections: ``C(s) G(s)`` (times ``control.pade(L, 8)`` for a dead time) in continuous
time, and ``C(z) G_zoh(z) z^-m`` with ``control.c2d`` and :func:`reference.sampled_controller`
for a sampled controller.
"""

import control
import numpy as np
import pytest
import scipy.optimize
from reference import controller, sampled_controller

import sostiae_jax as sj
from sostiae_jax import batching
from sostiae_jax.stability import lanes_poles, loop_batch, loop_poles, stability_margin

PAPER3 = ([1], [1, 3, 3, 1])
NMP = ([-0.5, 1], [1, 3, 3, 1])
INTEGRATOR = ([1], [1, 1, 0])
UNSTABLE = ([1], [1, 1, -2])
BIPROPER = ([1, 0.5], [1, 1])
LIGHT = ([1], [1, 0.2, 1])
LAG2 = ([1], [1, 2, 1])
H = 0.1


def _members(cases):
    """Members of one kind from ``(plant, structure, tf, delay, sample_time, b, c)``."""
    members = []
    for plant, structure, tf, delay, sample_time, b, c in cases:
        case = sj.make_case(
            plant,
            10.0,
            2.0,
            structure,
            tf=tf or None,
            delay=delay or None,
            sample_time=sample_time,
            setpoint_weight=b,
            derivative_weight=c,
        )
        members += batching.prepare(batching.Problem((case,)), sj.TuneOptions()).members
    assert len({m.kind for m in members}) == 1
    return members


def _as_tf(value, dt=0):
    if isinstance(value, control.TransferFunction):
        return value
    return control.tf([float(value)], [1.0], dt) if dt else control.tf([float(value)], [1.0])


def continuous_poles(plant, structure, gains, tf, delay=0.0):
    """Poles of the unit feedback of C G (e^{-Ls} as its Pade(8)), by python-control."""
    if not any(gains):
        return np.roots(plant[1]).astype(complex)  # no control: the plant's own poles
    loop = control.ss(_as_tf(controller(*gains, structure, tf)) * control.tf(*plant))
    if delay:
        loop = loop * control.ss(control.tf(*control.pade(delay, 8)))
    return np.linalg.eigvals(np.asarray(control.feedback(loop, 1).A))


def sampled_poles(plant, structure, gains, tf, periods):
    """Poles of the discrete loop C(z) G_zoh(z) z^-m in unit feedback."""
    loop = control.ss(_as_tf(sampled_controller(*gains, structure, tf, H), H))
    loop = loop * control.c2d(control.ss(control.tf(*plant)), H, "zoh")
    if periods:
        loop = loop * control.ss(control.tf([1], [1] + [0] * periods, H))
    return np.linalg.eigvals(np.asarray(control.feedback(loop, 1).A))


def assert_same_poles(got, expected, rtol=1e-7):
    got, expected = np.asarray(got), np.asarray(expected)
    assert got.size == expected.size, (np.sort_complex(got), np.sort_complex(expected))
    cost = np.abs(got[:, None] - expected[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(cost)
    scale = np.maximum(1.0, np.abs(expected[cols]))
    assert np.all(cost[rows, cols] <= rtol * scale), (
        np.sort_complex(got),
        np.sort_complex(expected),
    )


#: (plant, structure, tf, b, c), each with gain columns (stable and unstable loops)
CONTINUOUS = [
    (PAPER3, "PID", 0.0, 1.0, 1.0, [(2.8653, 1.1718, 2.6221), (50.0, 50.0, 0.0), (1.0, 0.0, 0.0)]),
    (UNSTABLE, "PID", 0.0, 0.5, 0.0, [(4.0, 1.0, 2.0), (0.5, 0.1, 0.0), (3.0, 0.0, 1.0)]),
    (NMP, "PI", 0.0, 1.0, 1.0, [(0.4, 0.3, 0.0), (3.0, 2.0, 0.0), (0.5, 0.0, 0.0)]),
    (INTEGRATOR, "PIDF", 0.2, 1.0, 0.0, [(0.5, 0.05, 0.8), (1.0, 0.0, 0.3), (0.1, 2.0, 0.0)]),
    (BIPROPER, "PIDF", 0.1, 0.0, 0.5, [(1.0, 1.0, 0.3), (0.0, 0.0, 0.0), (2.0, 0.5, 0.1)]),
    (LIGHT, "PI", 0.0, 1.0, 1.0, [(0.3, 0.2, 0.0), (0.3, 2.0, 0.0), (0.0, 0.0, 0.0)]),
]


@pytest.fixture(scope="module")
def continuous_batch():
    members = _members([(p, s, tf, 0.0, None, b, c) for p, s, tf, b, c, _ in CONTINUOUS])
    assert members[0].kind == "lanes"
    return loop_batch(members)


def _continuous_gains():
    return np.array([case[-1] for case in CONTINUOUS], dtype=float)


def test_continuous_stability_margin_matches_python_control(continuous_batch):
    gains = _continuous_gains()  # (L, C, 3)
    margin = stability_margin(continuous_batch, gains)
    assert margin.shape == gains.shape[:2]
    signs = set()
    for lane, (plant, structure, tf, _, _, columns) in enumerate(CONTINUOUS):
        for column, g in enumerate(columns):
            true_max = np.max(continuous_poles(plant, structure, g, tf).real)
            signs.add(bool(true_max < 0))
            assert (margin[lane, column] < 0) == (true_max < 0), (plant, g)
            # parked and padded modes sit at -1: the margin is the true one above that
            assert margin[lane, column] == pytest.approx(max(true_max, -1.0), abs=1e-7)
    assert signs == {True, False}


def test_continuous_loop_poles_are_python_controls(continuous_batch):
    for lane, (plant, structure, tf, _, _, columns) in enumerate(CONTINUOUS):
        for g in columns:
            got = loop_poles(continuous_batch, np.array(g), lane)
            assert_same_poles(got, continuous_poles(plant, structure, g, tf))


@pytest.mark.parametrize("structure, tf", [("PI", 0.0), ("PID", 0.0), ("PIDF", 0.1)])
def test_ki_zero_is_not_a_pole_at_zero(structure, tf):
    """P (or PD) control of a stable plant is stable; the unused integrator is no pole."""
    for kind_args in ((0.0, None), (0.0, H)):
        batch = loop_batch(_members([(PAPER3, structure, tf, *kind_args, 1.0, 1.0)]))
        gains = np.array([[[1.0, 0.0, 0.0], [0.5, 0.0, 0.2 if structure != "PI" else 0.0]]])
        margin = stability_margin(batch, gains)
        assert np.all(margin < 0)
        for g in gains[0]:
            poles = loop_poles(batch, g, 0)
            sampled = kind_args[1] is not None
            expected = (
                sampled_poles(PAPER3, structure, g, tf, 0)
                if sampled
                else continuous_poles(PAPER3, structure, g, tf)
            )
            assert_same_poles(poles, expected)
            assert not np.any(np.abs(poles - (1.0 if sampled else 0.0)) < 1e-9)


#: (plant, structure, tf, dead time in periods, b, c, gain columns); one plant order per batch
SAMPLED = [
    (PAPER3, "PI", 0.0, 0, 1.0, 1.0, [(1.0, 0.5, 0.0), (8.0, 4.0, 0.0), (1.0, 0.0, 0.0)]),
    (PAPER3, "PID", 0.0, 0, 0.5, 0.0, [(2.0, 0.8, 1.0), (200.0, 200.0, 50.0), (20, 20, 20)]),
    (PAPER3, "PID", 0.0, 3, 1.0, 1.0, [(1.0, 0.4, 0.5), (4.0, 2.0, 1.0), (0.3, 0.0, 0.0)]),
    (NMP, "PIDF", 0.2, 2, 1.0, 0.5, [(0.4, 0.3, 0.1), (3.0, 2.0, 0.5), (0.2, 0.1, 0.0)]),
]


@pytest.fixture(scope="module")
def sampled_batch():
    members = _members([(p, s, tf, m * H, H, b, c) for p, s, tf, m, b, c, _ in SAMPLED])
    assert members[0].kind == "sampled"
    return loop_batch(members)


def test_sampled_stability_margin_matches_the_discrete_closed_loop(sampled_batch):
    gains = np.array([case[-1] for case in SAMPLED], dtype=float)
    margin = stability_margin(sampled_batch, gains)
    signs = set()
    for lane, (plant, structure, tf, periods, _, _, columns) in enumerate(SAMPLED):
        for column, g in enumerate(columns):
            expected = sampled_poles(plant, structure, g, tf, periods)
            largest = np.max(np.abs(expected))
            signs.add(bool(largest < 1))
            assert (margin[lane, column] < 0) == (largest < 1), (plant, periods, g)
            # parked modes (an unused integrator, the unused delay line) sit at z = 0
            assert margin[lane, column] == pytest.approx(largest - 1.0, abs=1e-7)
    assert signs == {True, False}


def test_sampled_loop_poles_are_the_discrete_closed_loops(sampled_batch):
    for lane, (plant, structure, tf, periods, _, _, columns) in enumerate(SAMPLED):
        for g in columns:
            got = loop_poles(sampled_batch, np.array(g, dtype=float), lane)
            assert_same_poles(got, sampled_poles(plant, structure, g, tf, periods), rtol=1e-6)


@pytest.mark.parametrize("which", ["continuous", "sampled"])
def test_lanes_poles_are_each_lanes_python_control_poles(which, continuous_batch, sampled_batch):
    # every lane at once, lanes with different kept modes (Ki = 0, Kd = 0) in one call
    table, batch = (
        (CONTINUOUS, continuous_batch)
        if which == "continuous"
        else (
            SAMPLED,
            sampled_batch,
        )
    )
    for column in range(max(len(row[-1]) for row in table)):
        gains = np.array([row[-1][min(column, len(row[-1]) - 1)] for row in table], dtype=float)
        got = lanes_poles(batch, gains)
        assert len(got) == len(table)
        for lane, row in enumerate(table):
            if which == "continuous":
                plant, structure, tf = row[:3]
                expected = continuous_poles(plant, structure, gains[lane], tf)
            else:
                plant, structure, tf, periods = row[:4]
                expected = sampled_poles(plant, structure, gains[lane], tf, periods)
            assert_same_poles(got[lane], expected, rtol=1e-6)


DELAYED = [
    (LAG2, "PID", 0.0, 0.5, [(1.0, 0.6, 0.5), (6.0, 6.0, 0.0), (0.5, 0.0, 0.2)]),
    (([1], [1, 1]), "PI", 0.0, 1.0, [(0.5, 0.5, 0.0), (3.0, 1.0, 0.0), (0.8, 0.0, 0.0)]),
    (LIGHT, "PIDF", 0.1, 0.3, [(0.3, 0.2, 0.2), (2.0, 1.0, 0.0), (0.2, 0.1, 0.1)]),
]


def test_dead_time_loops_use_the_pade_8_stand_in():
    members = _members([(p, s, tf, delay, None, 1.0, 1.0) for p, s, tf, delay, _ in DELAYED])
    assert members[0].kind == "delay"
    batch = loop_batch(members)
    gains = np.array([case[-1] for case in DELAYED], dtype=float)
    margin = stability_margin(batch, gains)
    signs = set()
    for lane, (plant, structure, tf, delay, columns) in enumerate(DELAYED):
        for column, g in enumerate(columns):
            expected = continuous_poles(plant, structure, g, tf, delay)
            signs.add(bool(np.max(expected.real) < 0))
            assert (margin[lane, column] < 0) == (np.max(expected.real) < 0), (plant, g)
            got = loop_poles(batch, np.array(g), lane)
            assert_same_poles(got, expected, rtol=1e-6)
    assert signs == {True, False}
