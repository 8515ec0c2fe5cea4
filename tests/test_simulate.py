"""The reference simulators (one lane, vmap-ped here) against independent computations.

- :func:`~sostiae_jax.simulate.continuous_response` vs ``control.step_response`` of the closed
  loops built by python-control arithmetic (:func:`reference.closed_loops`);
- :func:`~sostiae_jax.simulate.delay_response` vs the RK4 delay line
  :func:`reference.rk4_delay_response` (the kernel is O(h^2) in the smooth part);
- :func:`~sostiae_jax.simulate.sampled_response` vs ``control.c2d`` and the backward-Euler PID
  sample by sample (:func:`reference.sampled_response`, and the 2-DOF form written here).

Every kernel is compiled once per shape: all cases of a kernel (both runs, ``exo = [1, 0]`` and
``[0, 1]``) go through one ``jit(vmap(...))`` call in a module-scoped fixture.
"""

import functools

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import (
    closed_loops,
    controller,
    lane,
    rk4_delay_response,
    sampled_response,
    stack,
)

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import simulate
from sostiae_jax.plant import as_plant

DT = 0.01
N_STEPS = 1250
T = np.arange(N_STEPS + 1) * DT
ORDER = 4  # every continuous and sampled lane is padded to this plant order
RUNS = {"setpoint": (1.0, 0.0), "load": (0.0, 1.0)}

PAPER3 = ([1], [1, 3, 3, 1])
NMP = ([-0.5, 1], [1, 3, 3, 1])
INTEGRATOR = ([1], [1, 1, 0])
UNSTABLE = ([1], [1, 1, -2])
BIPROPER = ([1, 0.5], [1, 1])
LIGHT = ([1], [1, 0.2, 1])
LAG1 = ([1], [1, 1])
LAG2 = ([1], [1, 2, 1])
LAG4 = ([1], [1, 4, 6, 4, 1])

#: (id, (num, den), structure, (Kp, Ki, Kd), Tf, b, c): stable loops without dead time
CONTINUOUS = [
    ("pid-impulse-jump", PAPER3, "PID", (2.8653, 1.1718, 2.6221), 0.0, 1.0, 1.0),
    ("pid-2dof", PAPER3, "PID", (2.8653, 1.1718, 2.6221), 0.0, 0.5, 0.0),
    ("pid-relative-degree-1", LAG1, "PID", (0.8218, 1.3517, 0.3), 0.0, 1.0, 1.0),
    ("pi-nmp", NMP, "PI", (0.4, 0.3, 0.0), 0.0, 0.0, 1.0),
    ("pidf-biproper", BIPROPER, "PIDF", (1.0, 1.0, 0.3), 0.1, 0.5, 0.5),
    ("pidf-integrator", INTEGRATOR, "PIDF", (0.5, 0.05, 0.8), 0.2, 1.0, 0.0),
    ("pid-unstable-plant", UNSTABLE, "PID", (4.0, 1.0, 2.0), 0.0, 1.0, 0.5),
    ("pidf-lightly-damped", LIGHT, "PIDF", (0.5, 0.3, 0.5), 0.1, 0.0, 0.5),
    ("pi-lightly-damped", LIGHT, "PI", (0.3, 0.2, 0.0), 0.0, 0.5, 0.0),
    ("pidf-order-4", LAG4, "PIDF", (1.0, 0.4, 1.0), 0.5, 0.0, 1.0),
    ("pd-no-integrator", LAG2, "PIDF", (2.0, 0.0, 0.5), 0.1, 1.0, 1.0),
]
#: far too much gain: the loop diverges; the states must be clipped, never inf/NaN
DIVERGING = (PAPER3, "PID", (500.0, 500.0, 0.0), 0.0, 1.0, 1.0)


def _proper_step(system, t):
    """Step response of ``system`` for ``t > 0`` (its right limits at ``t = 0``): a system
    improper by one degree, ``k s + R(s)``, has the impulse ``k delta`` left out."""
    num = np.trim_zeros(np.asarray(system.num[0][0], dtype=float), "f")
    den = np.asarray(system.den[0][0], dtype=float)
    if len(num) > len(den):
        quotient, remainder = np.polydiv(num, den)
        assert len(quotient) == 2, "improper by more than one degree"
        system = control.tf(remainder, den) + quotient[1]
    return control.step_response(system, t)[1]


def expected_continuous(plant, structure, gains, tf, b, c, run, t=T):
    """``(y, u)`` of the continuous loop by python-control (the impulse excluded from u)."""
    num, den = plant
    if run == "setpoint":
        to_y, to_u, _ = closed_loops(num, den, gains, structure, tf, b, c)
    else:
        _, _, to_y = closed_loops(num, den, gains, structure, tf, b, c)
        open_loop = controller(*gains, structure, tf) * control.tf(num, den)
        to_u = -control.minreal(open_loop / (1 + open_loop), verbose=False)
    return _proper_step(to_y, t), _proper_step(to_u, t)


def continuous_lanes(cases, h=DT):
    """Lanes and gains for each case, padded to :data:`ORDER`."""
    lanes, gains = [], []
    for plant, structure, g, tf, b, c in cases:
        p = as_plant(plant)
        lanes.append(lane(p, structure, tf, b, c, h=h, pad=ORDER - p.order))
        gains.append(g)
    return lanes, np.array(gains, dtype=float)


def _run_batch(kernel, lanes, gains, **static):
    """Every lane in both runs, one compiled call: ``{run: (y (L, N+1), u (L, N+1))}``."""
    count = len(lanes)
    batch = stack(lanes + lanes)
    exo = np.array([RUNS["setpoint"]] * count + [RUNS["load"]] * count)
    run = jax.jit(jax.vmap(functools.partial(kernel, **static)))
    y, u = run(batch, jnp.asarray(np.concatenate([gains, gains])), jnp.asarray(exo))
    y, u = np.asarray(y), np.asarray(u)
    return {"setpoint": (y[:count], u[:count]), "load": (y[count:], u[count:])}


@pytest.fixture(scope="module")
def continuous():
    cases = [case[1:] for case in CONTINUOUS] + [DIVERGING]
    lanes, gains = continuous_lanes(cases)
    return _run_batch(simulate.continuous_response, lanes, gains, n_steps=N_STEPS)


@pytest.mark.parametrize("run", list(RUNS))
@pytest.mark.parametrize("index", range(len(CONTINUOUS)), ids=[c[0] for c in CONTINUOUS])
def test_continuous_response_matches_python_control(continuous, index, run):
    y_expected, u_expected = expected_continuous(*CONTINUOUS[index][1:], run)
    y, u = continuous[run][0][index], continuous[run][1][index]
    np.testing.assert_allclose(y, y_expected, atol=1e-9, rtol=0)
    np.testing.assert_allclose(u, u_expected, atol=1e-9, rtol=0)


def test_ideal_derivative_impulse_is_left_out_of_u_and_enters_y_as_a_jump(continuous):
    """1/(s+1), ideal PID, c = 1: y(0+) = Kd/(1 + Kd); u(0+) is finite (the right limit)."""
    index = [c[0] for c in CONTINUOUS].index("pid-relative-degree-1")
    kp, _, kd = CONTINUOUS[index][3]
    y, u = continuous["setpoint"][0][index], continuous["setpoint"][1][index]
    assert y[0] == pytest.approx(kd / (1 + kd), abs=1e-12)
    # u(0+) = Kp (1 - y(0+)) - Kd y'(0+) with y' = -y + u: solve u(0+) = a - Kd (u(0+) - y(0+))
    y0 = kd / (1 + kd)
    assert u[0] == pytest.approx((kp * (1 - y0) + kd * y0) / (1 + kd), abs=1e-12)
    # with c = 0 there is no impulse and no jump at all
    index = [c[0] for c in CONTINUOUS].index("pid-2dof")
    assert continuous["setpoint"][0][index][0] == 0.0


def test_diverging_gains_stay_finite(continuous, delay, sampled):
    for results in (continuous, delay, sampled):
        for run in RUNS:
            y, u = results[run][0][-1], results[run][1][-1]
            assert np.all(np.isfinite(y)) and np.all(np.isfinite(u))
            assert np.max(np.abs(y)) > 1e6  # it did diverge, and was clipped, not overflowed
            assert np.max(np.abs(y)) < 1e3 * simulate.STATE_CLIP


# --- exact input dead time -------------------------------------------------------------------

#: (id, (num, den), delay, structure, gains, b, c); ideal PID only for relative degree >= 2
DELAYED = [
    ("pi-lag1", LAG1, 1.0, "PI", (0.5, 0.5, 0.0), 1.0, 1.0),
    ("pi-lag1-2dof", LAG1, 1.0, "PI", (0.5, 0.5, 0.0), 0.5, 1.0),
    ("pid-lag2-impulse", LAG2, 0.5, "PID", (1.0, 0.6, 0.5), 1.0, 1.0),
    ("pid-lag2-2dof", LAG2, 0.5, "PID", (1.0, 0.6, 0.5), 0.5, 0.0),
]
DELAY_ORDER = 2
RING = 128


@pytest.fixture(scope="module")
def delay():
    lanes, gains = [], []
    cases = [case[1:] for case in DELAYED] + [(LAG1, 1.0, "PI", (100.0, 100.0, 0.0), 1.0, 1.0)]
    for plant, dead_time, structure, g, b, c in cases:
        p = as_plant(plant)
        steps = int(round(dead_time / DT))
        lanes.append(lane(p, structure, 0.0, b, c, DT, steps, pad=DELAY_ORDER - p.order))
        gains.append(g)
    kernel = simulate.delay_response
    return _run_batch(kernel, lanes, np.array(gains), n_steps=N_STEPS, ring=RING)


@pytest.mark.parametrize(
    "index, run",
    [
        pytest.param(i, run, id=f"{case[0]}-{run}")
        for i, case in enumerate(DELAYED)
        for run in RUNS
        if run == "setpoint" or case[5:] == (1.0, 1.0)  # the weights do not act on a load run
    ],
)
def test_delay_response_matches_rk4_delay_line(delay, index, run):
    _, (num, den), dead_time, _, gains, b, c = DELAYED[index]
    load = 1.0 if run == "load" else 0.0
    t_ref, y_ref = rk4_delay_response(num, den, dead_time, *gains, T[-1], b=b, c=c, load=load)
    y = delay[run][0][index]
    assert np.max(np.abs(y - np.interp(T, t_ref, y_ref))) < 2e-3
    # nothing reaches the output before the dead time
    assert np.all(y[: int(round(dead_time / DT)) + 1] == 0.0)


def test_delay_response_u_is_the_law_on_y(delay):
    """u = F r - C y on the simulated y (PI: Kp (b r - y) + Ki int(r - y), trapezoid)."""
    for index, (_, _, _, structure, (kp, ki, _), b, _) in enumerate(DELAYED):
        if structure != "PI":
            continue
        for run, (r, d) in RUNS.items():
            y, u = delay[run][0][index], delay[run][1][index]
            error = r - y
            integral = np.concatenate([[0.0], np.cumsum(0.5 * (error[1:] + error[:-1]) * DT)])
            expected = kp * (b * r - y) + ki * integral
            assert np.max(np.abs(u - expected)) < 2e-4, (index, run)
            del d


# --- sampled controller ----------------------------------------------------------------------

PERIOD = 0.1
SUBSTEPS = 10
MAX_DELAY = 3

#: (id, (num, den), dead time in periods, structure, gains, Tf, b, c)
SAMPLED = [
    ("pi", PAPER3, 0, "PI", (1.0, 0.5, 0.0), 0.0, 1.0, 1.0),
    ("pid", PAPER3, 0, "PID", (2.0, 0.8, 1.0), 0.0, 1.0, 1.0),
    ("pid-dead-time", PAPER3, 3, "PID", (1.0, 0.4, 0.5), 0.0, 1.0, 1.0),
    ("pidf-dead-time", LAG2, 3, "PIDF", (1.5, 0.8, 0.5), 0.2, 1.0, 1.0),
    ("pi-biproper", BIPROPER, 0, "PI", (1.0, 1.0, 0.0), 0.0, 1.0, 1.0),
    ("pidf-biproper", BIPROPER, 0, "PIDF", (1.0, 1.0, 0.3), 0.1, 1.0, 1.0),
    ("pi-biproper-dead-time", BIPROPER, 1, "PI", (0.5, 0.5, 0.0), 0.0, 1.0, 1.0),
    ("pidf-integrator-2dof", INTEGRATOR, 0, "PIDF", (0.5, 0.05, 0.8), 0.2, 0.5, 0.0),
    ("pid-unstable-plant-2dof", UNSTABLE, 0, "PID", (4.0, 1.0, 2.0), 0.0, 1.0, 0.5),
    ("pi-lightly-damped-2dof", LIGHT, 2, "PI", (0.2, 0.1, 0.0), 0.0, 0.5, 1.0),
    ("pid-dead-time-2dof", PAPER3, 3, "PID", (1.0, 0.4, 0.5), 0.0, 0.0, 0.5),
]


def sampled_2dof(plant, periods, gains, structure, tf, b, c, r=1.0, d=0.0, steps=N_STEPS):
    """The 2-DOF backward-Euler PID (MATLAB pid2) sample by sample on ``control.c2d``:
    ``I += Ki h e``, ``D = (Tf D + Kd (e_d - e_d_prev))/(Tf + h)``, ``u = Kp e_p + I + D``."""
    kp, ki, kd = gains
    tf = tf if structure == "PIDF" else 0.0
    kd = 0.0 if structure == "PI" else kd
    h = PERIOD
    sys = control.ss(control.c2d(control.tf(*plant), h / SUBSTEPS, "zoh"))
    a, b_in = np.asarray(sys.A), np.asarray(sys.B)[:, 0]
    c_out, d_out = np.asarray(sys.C)[0], float(np.asarray(sys.D)[0, 0])
    x = np.zeros(a.shape[0])
    integral = derivative = previous = 0.0
    history = [0.0] * periods
    u = w = 0.0
    ys, us = [], []

    def law(y):
        integral_new = integral + ki * h * (r - y)
        derivative_new = (tf * derivative + kd * ((c * r - y) - previous)) / (tf + h)
        return kp * (b * r - y) + integral_new + derivative_new, integral_new, derivative_new

    for k in range(steps + 1):
        if k % SUBSTEPS == 0:
            if periods == 0:  # y = Cx + D (u + d), u affine in y: solve the algebraic loop
                free = c_out @ x + d_out * d
                slope = law(1.0)[0] - law(0.0)[0]
                u = law(free)[0] / (1.0 - slope * d_out)
                w = u + d
            else:
                w = history[-1]  # the delay line holds u + d: the load enters before it
            y = c_out @ x + d_out * w
            u, integral, derivative = law(y)
            previous = c * r - y
            if periods:
                history = [u + d] + history[:-1]
        ys.append(float(c_out @ x + d_out * w))
        us.append(u)
        x = a @ x + b_in * w
    return np.array(ys), np.array(us)


@pytest.fixture(scope="module")
def sampled():
    lanes, gains = [], []
    diverging = (PAPER3, 0, "PID", (200.0, 200.0, 50.0), 0.0, 1.0, 1.0)
    for plant, periods, structure, g, tf, b, c in [case[1:] for case in SAMPLED] + [diverging]:
        p = as_plant(plant)
        lanes.append(lane(p, structure, tf, b, c, DT, periods, period=PERIOD, pad=ORDER - p.order))
        gains.append(g)
    static = {"n_steps": N_STEPS, "substeps": SUBSTEPS, "max_delay": MAX_DELAY}
    return _run_batch(simulate.sampled_response, lanes, np.array(gains), **static)


@pytest.mark.parametrize("run", list(RUNS))
@pytest.mark.parametrize("index", range(len(SAMPLED)), ids=[c[0] for c in SAMPLED])
def test_sampled_response_matches_c2d_and_the_backward_euler_pid(sampled, index, run):
    _, (num, den), periods, structure, gains, tf, b, c = SAMPLED[index]
    d = 1.0 if run == "load" else 0.0
    y_expected, u_expected = sampled_2dof((num, den), periods, gains, structure, tf, b, c, 1 - d, d)
    y, u = sampled[run][0][index], sampled[run][1][index]
    np.testing.assert_allclose(y, y_expected, atol=1e-9, rtol=0)
    np.testing.assert_allclose(u, u_expected, atol=1e-9, rtol=0)


def test_the_2dof_oracle_is_the_shared_one_for_one_dof():
    for _, plant, periods, structure, gains, tf, _, _ in SAMPLED[:7]:
        for d in (0.0, 1.0):
            mine = sampled_2dof(plant, periods, gains, structure, tf, 1.0, 1.0, 1 - d, d, 300)
            args = (periods, gains, structure, tf, PERIOD, SUBSTEPS, 300)
            shared = sampled_response(*plant, *args, d=d)
            np.testing.assert_allclose(mine, shared, atol=1e-10)


def test_sampled_u_is_held_and_y_lags_by_the_dead_time(sampled):
    for index, case in enumerate(SAMPLED):
        periods = case[2]
        y, u = sampled["setpoint"][0][index], sampled["setpoint"][1][index]
        held = u[: N_STEPS // SUBSTEPS * SUBSTEPS].reshape(-1, SUBSTEPS)
        assert np.all(held == held[:, :1])
        if periods and case[1] != BIPROPER:
            assert np.all(y[: periods * SUBSTEPS + 1] == 0.0)
