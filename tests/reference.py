"""Independent computations the tests compare the package against (python-control, NumPy RK4).

Nothing here imports the package's simulator: responses come from ``control.step_response`` on
``control.feedback(C*G, 1)``, or, with a dead time, from a fixed-step RK4 of the delay-differential
equation with a history buffer.
"""

from __future__ import annotations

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


def rk4_delay_response(num, den, delay, kp, ki, kd, t_end, h=1e-3):
    """Unit-step response of ``C G e^{-delay s}`` in unit feedback by RK4 with a delay line.

    Ideal PID only for relative degree >= 2 (the derivative's impulse enters at t = delay).
    Returns ``(t, y)`` on the RK4 grid.
    """
    sys = control.ss(control.tf(num, den))
    a, b, c = np.asarray(sys.A), np.asarray(sys.B).ravel(), np.asarray(sys.C).ravel()
    m = int(round(delay / h))
    steps = int(round(t_end / h))
    x = np.zeros(a.shape[0])
    xi = 0.0
    u_hist = np.zeros(steps + 1)
    ys = np.zeros(steps + 1)
    ca = c @ a

    def u_of(x, xi):
        return kp * (1.0 - c @ x) + ki * xi - kd * (ca @ x)

    def w_at(j):
        return u_hist[j] if j >= 0 else 0.0

    for k in range(steps):
        if k == m:
            x = x + b * kd
        ys[k] = c @ x
        u_hist[k] = u_of(x, xi)
        w0 = w_at(k - m)
        w1 = w_at(k - m + 1) if k - m + 1 <= k else w0
        if k - m == -1:
            w1 = 0.0  # u(0-) = 0
        wm = 0.5 * (w0 + w1)

        def f(x, xi, w):
            return a @ x + b * w, 1.0 - c @ x

        k1 = f(x, xi, w0)
        k2 = f(x + h / 2 * k1[0], xi + h / 2 * k1[1], wm)
        k3 = f(x + h / 2 * k2[0], xi + h / 2 * k2[1], wm)
        k4 = f(x + h * k3[0], xi + h * k3[1], w1)
        x = x + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        xi = xi + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    ys[steps] = c @ x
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
