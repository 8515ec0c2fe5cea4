"""Independent computations the tests compare the package against, and the tests' shared
builders (the one helper module of the suite).

Nothing here imports the package's simulator or its controller law: responses come from
``control.step_response`` on closed loops built with python-control arithmetic (``C``, the 2-DOF
``F``, MATLAB's backward-Euler sampled PID), from a fixed-step RK4 of the delay-differential
equation with a history buffer, or from a sample-by-sample simulation of ``control.c2d``.
:func:`lane` builds the core's per-lane arrays from a plant (a builder, not an oracle).
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import control
import numpy as np

S = control.tf("s")


def controller(kp, ki, kd, structure, tf=0.0):
    """C(s); with Ki = 0 the integrator is left out (a P/PD controller has no pole at 0)."""
    integral = ki / S if ki != 0.0 else 0.0
    if structure == "PI":
        return kp + integral
    if structure == "PID":
        return kp + integral + kd * S
    return kp + integral + kd * S / (tf * S + 1)


def reference_part(kp, ki, kd, structure, tf=0.0, b=1.0, c=1.0):
    """F(s) = Kp b + Ki/s + c D(s) of the 2-DOF controller (MATLAB pid2's setpoint part)."""
    integral = ki / S if ki != 0.0 else 0.0
    if structure == "PI":
        return kp * b + integral
    if structure == "PID":
        return kp * b + integral + c * kd * S
    return kp * b + integral + c * kd * S / (tf * S + 1)


def sampled_controller(kp, ki, kd, structure, tf, h):
    """MATLAB ``pid(Kp, Ki, Kd, Tf, h, 'IFormula', 'BackwardEuler', 'DFormula', 'BackwardEuler')``
    as python-control arithmetic: ``Kp + Ki h z/(z-1) + Kd/(Tf + h z/(z-1))`` (Tf = 0 for PID)."""
    z = control.tf([1, 0], [1], h)
    value = kp + ki * h * z / (z - 1)
    if structure != "PI" and kd != 0.0:
        value = value + kd / ((tf if structure == "PIDF" else 0.0) + h * z / (z - 1))
    return control.minreal(value, verbose=False)


def _coefficients(system):
    if not isinstance(system, control.TransferFunction):  # a P controller: a number
        system = control.tf([float(system)], [1.0])
    return np.asarray(system.num[0][0], dtype=float), np.asarray(system.den[0][0], dtype=float)


def closed_loops(num, den, gains, structure, tf=0.0, b=1.0, c=1.0):
    """``(setpoint -> y, setpoint -> u, load -> y)`` of the continuous loop, python-control.

    Built from the polynomials of ``G = nG/dG``, ``C = nC/dC`` and ``F = nF/dF`` (python-control
    arithmetic) as exact ratios over the characteristic polynomial ``dG dC + nG nC``:
    ``F G/(1 + C G) = nF nG dC / (dF char)``, ``F/(1 + C G) = nF dG dC / (dF char)``,
    ``G/(1 + C G) = nG dC / char``, with the common factor ``dC = dF`` of C and F taken out.
    (``control.feedback`` followed by ``control.minreal`` cancels near pairs approximately and
    at high gains misses the load response by 2e-5 relative.)"""
    n_g, d_g = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    n_c, d_c = _coefficients(controller(*gains, structure, tf))
    n_f, d_f = _coefficients(reference_part(*gains, structure, tf, b, c))
    char = np.polyadd(np.polymul(d_g, d_c), np.polymul(n_g, n_c))
    if d_f.shape == d_c.shape and np.allclose(d_f, d_c, rtol=0.0, atol=0.0):
        common = np.array([1.0])  # dC / dF
        over = np.array([1.0])
    else:
        common, over = d_c, d_f
    return (
        control.tf(np.polymul(np.polymul(n_f, n_g), common), np.polymul(over, char)),
        control.tf(np.polymul(np.polymul(n_f, d_g), common), np.polymul(over, char)),
        control.tf(np.polymul(n_g, d_c), char),
    )


def sampled_response(num, den, delay_periods, gains, structure, tf, h, substeps, steps, d=0.0):
    """``(y, u)`` of the sampled loop on the fine grid ``dt = h / substeps``: the plant by
    ``control.c2d(G, dt, 'zoh')``, the controller :func:`sampled_controller` realised by
    ``control.ss``, updated every ``substeps`` steps, a dead time of ``delay_periods`` samples
    and a constant load ``d`` at the plant input, before the dead time (setpoint 1 if
    ``d == 0``, else 0)."""
    r = 0.0 if d else 1.0
    plant = control.ss(control.c2d(control.tf(num, den), h / substeps, "zoh"))
    a, b_in, c_out, d_out = (np.asarray(m) for m in (plant.A, plant.B, plant.C, plant.D))
    law = control.ss(sampled_controller(*gains, structure, tf, h))
    ac, bc, cc, dc = (np.asarray(m) for m in (law.A, law.B, law.C, law.D))
    x = np.zeros(a.shape[0])
    xc = np.zeros(ac.shape[0])
    history = [0.0] * delay_periods
    ys, us = [], []
    w = u = 0.0
    for k in range(steps + 1):
        if k % substeps == 0:
            if delay_periods == 0:  # algebraic loop of a biproper plant: solve for u
                u = (cc @ xc).item() + dc.item() * (r - (c_out @ x).item() - d_out.item() * d)
                u /= 1.0 + dc.item() * d_out.item()
                w = u + d
            else:
                w = history[-1]  # the delay line holds u + d: the load enters before the delay
            error = r - ((c_out @ x).item() + d_out.item() * w)
            if delay_periods:
                u = (cc @ xc).item() + dc.item() * error
                history = [u + d] + history[:-1]
            xc = ac @ xc + bc[:, 0] * error
        ys.append((c_out @ x).item() + d_out.item() * w)
        us.append(u)
        x = a @ x + b_in[:, 0] * w
    return np.array(ys), np.array(us)


def lane(plant, structure, tf=0.0, b=1.0, c=1.0, h=0.01, delay_steps=0, period=0.0, pad=0):
    """The core's :class:`~sostiae_jax.simulate.LaneArrays` of one loop (a builder)."""
    import jax.numpy as jnp

    from sostiae_jax.controller import structure_flags
    from sostiae_jax.loop import PlantArrays
    from sostiae_jax.simulate import LaneArrays

    n = plant.order + pad
    a = -np.eye(n)
    a[: plant.order, : plant.order] = plant.a
    b_vec = np.zeros(n)
    b_vec[: plant.order] = plant.b
    c_vec = np.zeros(n)
    c_vec[: plant.order] = plant.c
    ideal, filtered = structure_flags(structure)
    return LaneArrays(
        PlantArrays(jnp.asarray(a), jnp.asarray(b_vec), jnp.asarray(c_vec), jnp.asarray(plant.d)),
        jnp.asarray(ideal),
        jnp.asarray(filtered),
        jnp.asarray(tf if tf else 1.0),
        jnp.asarray(b),
        jnp.asarray(c),
        jnp.asarray(h),
        jnp.asarray(delay_steps),
        jnp.asarray(period),
    )


def stack(lanes):
    """A batch (leading axis) of :func:`lane` results."""
    import jax

    return jax.tree_util.tree_map(lambda *leaves: np.stack(leaves), *lanes)


def rk4_delay_response(num, den, delay, kp, ki, kd, t_end, h=1e-3, b=1.0, c=1.0, load=0.0):
    """Step response of ``C G e^{-delay s}`` in unit feedback by RK4 with a delay line.

    The 2-DOF law ``u = Kp (b r - y) + Ki int(r - y) + Kd (c r - y)'``, ideal PID only for
    relative degree >= 2 (the derivative's impulse ``Kd c r`` enters at t = delay). With
    ``load`` the setpoint is 0 and a constant ``load`` enters at the plant input (before the
    delay). Returns ``(t, y)`` on the RK4 grid.
    """
    r = 0.0 if load else 1.0
    sys = control.ss(control.tf(num, den))
    a, b_in, c_out = np.asarray(sys.A), np.asarray(sys.B).ravel(), np.asarray(sys.C).ravel()
    m = int(round(delay / h))
    steps = int(round(t_end / h))
    x = np.zeros(a.shape[0])
    xi = 0.0
    u_hist = np.zeros(steps + 1)
    ys = np.zeros(steps + 1)
    ca = c_out @ a

    def u_of(x, xi):
        return kp * (b * r - c_out @ x) + ki * xi - kd * (ca @ x) + load

    def w_at(j):
        return u_hist[j] if j >= 0 else 0.0

    for k in range(steps):
        if k == m:
            x = x + b_in * kd * c * r
        ys[k] = c_out @ x
        u_hist[k] = u_of(x, xi)
        w0 = w_at(k - m)
        w1 = w_at(k - m + 1) if k - m + 1 <= k else w0
        if k - m == -1:
            w1 = 0.0  # u(0-) = 0
        wm = 0.5 * (w0 + w1)

        def f(x, xi, w):
            return a @ x + b_in * w, r - c_out @ x

        k1 = f(x, xi, w0)
        k2 = f(x + h / 2 * k1[0], xi + h / 2 * k1[1], wm)
        k3 = f(x + h / 2 * k2[0], xi + h / 2 * k2[1], wm)
        k4 = f(x + h * k3[0], xi + h * k3[1], w1)
        x = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        xi = xi + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    ys[steps] = c_out @ x
    return np.arange(steps + 1) * h, ys


def independent_figures(num, den, delay, kp, ki, kd, structure, tf, t, y_target, pade_order=8):
    """Objective, IAE, settling time, overshoot and stability of given gains, independently."""
    plant = control.tf(num, den)
    loop_tf = controller(kp, ki, kd, structure, tf) * plant
    if delay > 0.0:
        t_fine, y_fine = rk4_delay_response(num, den, delay, kp, ki, kd, t[-1] + 1e-9)
        y = np.interp(t, t_fine, y_fine)
        pade = control.tf(*control.pade(delay, pade_order))
        closed = control.feedback(loop_tf * pade, 1)
    else:
        closed = control.feedback(loop_tf, 1)
        _, y = control.step_response(closed, t)
    poles = control.poles(closed)
    stable = bool(np.all(poles.real < 0))
    final = float(np.real(control.dcgain(closed))) if stable else y[-1]
    info = control.step_info(y, t, yfinal=final, SettlingTimeThreshold=0.02)
    return {
        "objective": float(np.trapezoid(np.abs(y_target - y), t)),
        "iae": float(np.trapezoid(np.abs(1.0 - y), t)),
        "settling_time": float(info["SettlingTime"]),
        "overshoot": float(info["Overshoot"]),
        "stable": stable,
        "y": y,
    }


def independent_figures_of(result):
    """:func:`independent_figures` for the gains, plant, grid and target of a TuneResult."""
    plant = result.plant
    return independent_figures(
        plant.num,
        plant.den,
        plant.delay,
        result.kp,
        result.ki,
        result.kd,
        result.structure,
        result.tf,
        result.t,
        result.y_target,
    )


def search_objective(case):
    """The search's objective of one case (or a robust ``Problem``: its aggregate) on the
    reporting grid, as a function of absolute gains ``(k, 3) -> (k,)`` (evaluated by the
    package's simulator, in batches of 64: the same objective the search minimises, for an
    independent optimiser to minimise)."""
    from sostiae_jax import TuneOptions
    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.search import objective_values

    problem = case if isinstance(case, Problem) else Problem((case,))
    item = prepare(problem, TuneOptions())
    chunk = make_chunk([item], 1)

    def evaluate(gains):
        gains = np.atleast_2d(gains)
        values = []
        for start in range(0, len(gains), 64):
            part = np.zeros((64, 3))
            block = gains[start : start + 64] / item.scale
            part[: len(block)] = block
            theta = np.clip(part, item.lower, item.upper)[:, None, :]
            values.append(objective_values(chunk, "report", theta)[: len(block), 0])
        values = np.concatenate(values)
        return np.where(np.isfinite(values), values, 1e9)

    return evaluate, item.scale, item.upper > item.lower


def scipy_minimum(case, seed=0, generations=60, polish=200):
    """An independent global search of the case's objective: SciPy's differential evolution
    (population 64, vectorised, over log10 of the normalised free gains in [-3, 2.5]), then a
    Nelder-Mead polish of its best point. Returns ``(objective, gains)``."""
    import scipy.optimize

    evaluate, scale, free = search_objective(case)
    index = np.nonzero(free)[0]

    def gains_of(z):
        z = np.atleast_2d(z)
        theta = np.zeros((len(z), 3))
        theta[:, index] = 10.0**z
        return theta * scale

    result = scipy.optimize.differential_evolution(
        lambda z: evaluate(gains_of(z.T)),
        [(-3.0, 2.5)] * len(index),
        popsize=16,
        maxiter=generations,
        tol=1e-10,
        seed=seed,
        polish=False,
        vectorized=True,
        updating="deferred",
        init="sobol",
    )
    best = scipy.optimize.minimize(
        lambda z: evaluate(gains_of(z))[0],
        result.x,
        method="Nelder-Mead",
        options={"xatol": 1e-9, "fatol": 1e-12, "maxfev": polish},
    )
    z = best.x if best.fun < result.fun else result.x
    return float(min(best.fun, result.fun)), gains_of(z)[0]


# The child gets Python's default SIGINT handler whatever this test process inherited (a
# shell's background job inherits SIGINT ignored, which the package rightly respects).
def eq3_target(t, ts=2.5, po=1.0):
    """The eq. (3) target's unit-step response, by python-control (eqs. 1-2 written out)."""
    zeta = 1.0 if po == 0 else -math.log(po / 100) / math.sqrt(math.pi**2 + math.log(po / 100) ** 2)
    wn = 4.0 / (zeta * ts)
    _, y = control.step_response(control.tf([wn**2], [1.0, 2 * zeta * wn, wn**2]), t)
    return y


def criterion(name, t, error):
    """The IAE, ISE or ITAE of ``error`` on ``t`` by NumPy's trapezoid rule."""
    integrand = {"iae": np.abs(error), "ise": error**2, "itae": t * np.abs(error)}[name]
    return float(np.trapezoid(integrand, t))


def python_control_runs(case, gains, t):
    """``(y, u or None, y_load)`` of a continuous case without dead time, by python-control."""
    plant = case.plant
    to_y, to_u, load_to_y = closed_loops(
        plant.num,
        plant.den,
        gains,
        case.structure,
        case.tf,
        case.setpoint_weight,
        case.derivative_weight,
    )
    proper = len(to_u.num[0][0]) <= len(to_u.den[0][0])  # not with the ideal derivative's kick
    u = control.step_response(to_u, t)[1] if proper else None
    return control.step_response(to_y, t)[1], u, control.step_response(load_to_y, t)[1]


def search_value(case, gains):
    """The objective the search minimises (:func:`search_objective`) at absolute gains."""
    evaluate, _, _ = search_objective(case)
    return float(evaluate(np.atleast_2d(gains))[0])


_SHIM = (
    "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "runpy.run_module('sostiae_jax', run_name='__main__')"
)


def start_held(args, hold):
    """Start the CLI with its test hook: once ``hold`` rows are stored it says so on stderr and
    waits, mid-run, for a signal. Returns once it is held: no polling, no timing, no race."""
    process = subprocess.Popen(
        [sys.executable, "-c", _SHIM, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "SOSTIAE_JAX_TEST_HOLD": str(hold)},
    )
    for line in process.stderr:
        if "test hold" in line:
            return process
    process.wait(timeout=60)
    raise AssertionError(f"the run ended (exit {process.returncode}) without reaching the hold")
