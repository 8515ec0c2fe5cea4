"""A faithful SciPy port of the paper's MATLAB tuner: the baseline of the throughput benchmark.

For each case, ``scipy.optimize.minimize(method="SLSQP")`` from zero gains with bounds [0, inf)
and at most 3000 function evaluations (the paper's ``fmincon`` settings), on an objective that
builds ``control.feedback(C*G, 1)`` and calls ``control.step_response`` on the paper grid
``t = 0:0.01:5 Ts`` (section 3.2). One case after another, as a Python user would write it.
``restarts`` adds random starts (the best stable result is kept), since one start fails on harder
plants. Dead time is not supported here (python-control has none): cases with a delay use a
Pade(8) stand-in, which is what such a user would reach for.
"""

from __future__ import annotations

import time
import warnings

import control
import numpy as np
import scipy.optimize

S = control.tf("s")


def _controller(x, structure, tf):
    kp, ki, kd = x
    if structure == "PI":
        return kp + ki / S
    if structure == "PID":
        return kp + ki / S + kd * S
    return kp + ki / S + kd * S / (tf * S + 1)


def _grid(ts):
    horizon = 5.0 * ts
    dt = 0.01
    if horizon / dt < 500:
        dt = horizon / 500
    elif horizon / dt > 20000:
        dt = horizon / 20000
    return np.arange(0.0, horizon + 1e-9, dt)


def target(t, ts, po):
    if po == 0:
        zeta = 1.0
    else:
        lp = np.log(po / 100.0)
        zeta = -lp / np.sqrt(np.pi**2 + lp**2)
    wn = 4.0 / (zeta * ts)
    _, y = control.step_response(control.tf([wn**2], [1, 2 * zeta * wn, wn**2]), t)
    return y


def tune_case(num, den, ts, po, structure="PID", tf=0.0, delay=0.0, restarts=0, seed=0):
    """Tune one case; returns dict(kp, ki, kd, objective, stable, seconds, evaluations)."""
    plant = control.tf(num, den)
    if delay > 0:
        plant = plant * control.tf(*control.pade(delay, 8))
    t = _grid(ts)
    y_target = target(t, ts, po)
    evaluations = 0

    def objective(x):
        nonlocal evaluations
        evaluations += 1
        x = np.array([x[0], x[1], x[2] if structure != "PI" else 0.0])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            closed = control.feedback(_controller(x, structure, tf) * plant, 1)
            _, y = control.step_response(closed, t)
        value = np.trapezoid(np.abs(y_target - y), t)
        return value if np.isfinite(value) else 1e10

    bounds = [(0, None), (0, None), (0, 0) if structure == "PI" else (0, None)]
    rng = np.random.default_rng(seed)
    starts = [np.zeros(3)] + [rng.uniform(0, 3, 3) for _ in range(restarts)]
    start_time = time.perf_counter()
    best = None
    for x0 in starts:
        if structure == "PI":
            x0 = x0.copy()
            x0[2] = 0.0
        res = scipy.optimize.minimize(
            objective, x0, method="SLSQP", bounds=bounds, options={"maxiter": 3000}
        )
        x = np.array(res.x)
        closed = control.feedback(_controller(x, structure, tf) * plant, 1)
        stable = bool(np.all(control.poles(closed).real < 0))
        candidate = (not stable, float(res.fun), x, stable)
        if best is None or candidate[:2] < best[:2]:
            best = candidate
        if evaluations >= 3000:
            break
    assert best is not None
    _, fun, x, stable = best
    return {
        "kp": float(x[0]),
        "ki": float(x[1]),
        "kd": float(x[2]),
        "objective": fun,
        "stable": stable,
        "seconds": time.perf_counter() - start_time,
        "evaluations": evaluations,
    }


if __name__ == "__main__":
    for den in ([1, 1], [1, 2, 1], [1, 3, 3, 1]):
        print(den, tune_case([1], den, 2.5, 1.0))
