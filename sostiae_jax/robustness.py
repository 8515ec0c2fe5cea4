"""Robustness figures of a tuned loop, on the exact dead time (frequency response, not Pade).

For the loop ``L(jw) = C(jw) G(jw) e^{-jwL}``: gain and phase margins and their crossover
frequencies (interpolated on a dense frequency grid; checked against ``control.stability_margins``
in the tests), the delay margin
``PM / w_gc``, the maximum sensitivity ``Ms = max |1/(1 + L(jw))|``, and a Nyquist decision of
closed-loop stability that uses the exact delay (argument principle on ``Re s = eps``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import scipy.signal

from .plant import Plant

__all__ = [
    "ControlEffort",
    "Margins",
    "control_effort",
    "control_signal",
    "controller_response",
    "loop_response",
    "margins",
    "nyquist_stable",
    "frequency_grid",
]


class Margins(NamedTuple):
    """Classical robustness figures; ``inf`` where a crossover does not exist.

    ``gain_margin`` is linear (not dB); ``phase_margin`` in degrees; frequencies in rad/s;
    ``delay_margin`` in seconds (extra dead time the loop tolerates); ``ms`` is the peak of the
    sensitivity magnitude, at ``ms_frequency``.
    """

    gain_margin: float
    phase_margin: float
    phase_crossover: float
    gain_crossover: float
    delay_margin: float
    ms: float
    ms_frequency: float


def frequency_grid(ts: float, points: int = 4000) -> np.ndarray:
    """Log-spaced frequencies from 1e-3/Ts to 1e3/Ts rad/s."""
    return np.logspace(-3.0, 3.0, points) / ts


def controller_response(
    kp: float, ki: float, kd: float, structure: str, tf: float, s: np.ndarray
) -> np.ndarray:
    """``C(s)`` at complex points ``s`` for PI, ideal PID or PIDF."""
    value = kp + ki / s
    if structure == "PID":
        value = value + kd * s
    elif structure == "PIDF":
        value = value + kd * s / (tf * s + 1.0)
    return value


def loop_response(plant: Plant, kp, ki, kd, structure, tf, s: np.ndarray) -> np.ndarray:
    """``L(s) = C(s) G(s) e^{-s L}`` at complex points ``s`` (exact delay)."""
    g = np.polyval(plant.num, s) / np.polyval(plant.den, s) * np.exp(-s * plant.delay)
    return controller_response(kp, ki, kd, structure, tf, s) * g


def _crossings(values: np.ndarray, level: float, omega: np.ndarray) -> np.ndarray:
    """Frequencies where ``values`` crosses ``level``, interpolated linearly in log(omega)."""
    side = values - level
    index = np.nonzero(np.sign(side[:-1]) * np.sign(side[1:]) < 0)[0]
    fraction = side[index] / (side[index] - side[index + 1])
    log_w = np.log(omega)
    return np.exp(log_w[index] + fraction * (log_w[index + 1] - log_w[index]))


def margins(plant: Plant, kp, ki, kd, structure, tf, ts: float) -> Margins:
    """The :class:`Margins` of a loop, on the grid of :func:`frequency_grid`.

    Crossovers are interpolated between grid points; with several, the smallest gain margin
    and the smallest phase margin are reported (as ``control.stability_margins`` does).
    """
    omega = frequency_grid(ts)
    response = loop_response(plant, kp, ki, kd, structure, tf, 1j * omega)
    sensitivity = np.abs(1.0 / (1.0 + response))
    peak = int(np.argmax(sensitivity))
    with np.errstate(divide="ignore"):  # |L| = 0 for zero gains: no crossover at all
        log_magnitude = np.log(np.abs(response))
    phase = np.degrees(np.unwrap(np.angle(response)))

    def at(w: np.ndarray) -> np.ndarray:
        return loop_response(plant, kp, ki, kd, structure, tf, 1j * w)

    gain_crossings = _crossings(log_magnitude, 0.0, omega)
    pm, wgc = math.inf, math.inf
    if gain_crossings.size:
        margin = (np.degrees(np.angle(at(gain_crossings))) + 180.0) % 360.0
        margin = np.where(margin > 180.0, margin - 360.0, margin)
        k = int(np.argmin(margin))
        pm, wgc = float(margin[k]), float(gain_crossings[k])
    gm, wpc = math.inf, math.inf
    phase_crossings = np.concatenate(
        [_crossings(phase, -180.0 + 360.0 * n, omega) for n in range(-20, 21)]
    )
    if phase_crossings.size:
        gains = 1.0 / np.abs(at(phase_crossings))
        k = int(np.argmin(gains))
        gm, wpc = float(gains[k]), float(phase_crossings[k])
    delay_margin = max(math.radians(pm) / wgc, 0.0) if math.isfinite(pm) else math.inf
    return Margins(gm, pm, wpc, wgc, delay_margin, float(sensitivity[peak]), float(omega[peak]))


def nyquist_stable(plant: Plant, kp, ki, kd, structure, tf, ts: float) -> bool | None:
    """Closed-loop stability with the exact dead time, by the argument principle.

    Counts the zeros of ``1 + L(s)`` right of ``Re s = eps`` (``eps = 1e-7/Ts``, which moves
    the integrators' poles at 0 off the contour): ``Z = P - (winding of 1 + L along
    eps + jw, w from -inf to inf)``, with ``P`` the open-loop poles right of the line. Returns
    ``None`` when ``|L|`` does not fall below 0.5 at high frequency (a biproper loop), where the
    test is not conclusive.
    """
    eps = 1e-7 / ts
    omega = np.concatenate([[0.0], np.logspace(-9.0, 5.0, 60000) / ts])
    values = 1.0 + loop_response(plant, kp, ki, kd, structure, tf, eps + 1j * omega)
    if not np.all(np.isfinite(values)) or abs(values[-1] - 1.0) > 0.5:
        return None
    half = np.unwrap(np.angle(values))
    winding = 2.0 * (half[-1] - half[0]) / (2.0 * math.pi)  # the negative half mirrors it
    poles = np.roots(plant.den)
    controller_poles = [0.0] if ki != 0.0 else []
    if structure == "PIDF":
        controller_poles.append(-1.0 / tf)
    open_loop = np.concatenate([poles, controller_poles]).real
    unstable = int(np.sum(open_loop > eps))
    zeros = unstable - int(round(winding))
    return zeros == 0


class ControlEffort(NamedTuple):
    """Peak ``|u|`` and total variation ``sum |u[k+1] - u[k]|`` of the control signal for the
    unit step, on the reporting grid. For ideal PID the derivative's impulse at t = 0 (area
    ``Kd``) is excluded: it has no finite peak."""

    peak: float
    total_variation: float


def control_signal(
    t: np.ndarray, y: np.ndarray, kp, ki, kd, structure: str, tf: float
) -> np.ndarray:
    """``u(t)`` rebuilt from the error ``e = 1 - y`` on the grid ``t``.

    ``u = Kp e + Ki int e`` (trapezoidal) ``+ Kd de/dt`` (ideal PID: central differences, for
    ``t > 0``) or ``+ (Kd/Tf)(e - xf)`` with ``xf' = (e - xf)/Tf`` integrated exactly for ``e``
    linear between samples (PIDF; ``t`` must be uniform). ``u[0]`` is ``u(0+)``.
    """
    e = 1.0 - np.asarray(y, dtype=np.float64)
    dt = np.diff(t)
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (e[1:] + e[:-1]) * dt)])
    u = kp * e + ki * integral
    if structure == "PID" and kd != 0.0:
        u = u + kd * np.gradient(e, t, edge_order=2)
    elif structure == "PIDF" and kd != 0.0:
        # the filter starts at rest; over a step of a uniform grid with e linear,
        # xf[k+1] = a xf[k] + (1 - a) e[k] + (h - Tf (1 - a)) (e[k+1] - e[k]) / h exactly
        h = float(t[1] - t[0])
        a = math.exp(-h / tf)
        drive = (1.0 - a) * e[:-1] + (h - tf * (1.0 - a)) * np.diff(e) / h
        xf = np.concatenate([[0.0], scipy.signal.lfilter([1.0], [1.0, -a], drive)])
        u = u + kd / tf * (e - xf)
    return u


def control_effort(t, y, kp, ki, kd, structure, tf) -> ControlEffort:
    """The :class:`ControlEffort` of a step response (see :func:`control_signal`)."""
    u = control_signal(t, y, kp, ki, kd, structure, tf)
    return ControlEffort(float(np.max(np.abs(u))), float(np.sum(np.abs(np.diff(u)))))
