"""Classical tuning rules to compare against: Skogestad's half rule and SIMC PI.

Reference: S. Skogestad, "Simple analytic rules for model reduction and PID controller tuning",
J. Process Control 13 (2003) 291-309. The half rule turns a plant with real stable poles,
left- or right-half-plane real zeros and a dead time into a first-order-plus-dead-time model
``K e^{-theta s} / (T s + 1)`` (or an integrating one, ``K e^{-theta s} / s``); SIMC then gives
``Kc = T / (K (tau_c + theta))``, ``tau_I = min(T, 4 (tau_c + theta))`` with ``tau_c = theta`` by
default ("tight control").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .plant import Plant

__all__ = ["Fopdt", "half_rule", "simc_pi"]


class Fopdt(NamedTuple):
    """``gain e^{-delay s} / (time_constant s + 1)``, or ``gain e^{-delay s} / s`` if
    ``integrating``."""

    gain: float
    time_constant: float
    delay: float
    integrating: bool = False


def half_rule(plant: Plant) -> Fopdt:
    """Skogestad's half rule: the largest lag is kept, half the second goes to it and to the delay,
    the rest (and every right-half-plane zero's time constant) to the delay.

    Raises ``ValueError`` for complex poles, unstable poles or left-half-plane zeros, which the
    simple rule does not cover.
    """
    poles = np.roots(plant.den)
    zeros = np.roots(plant.num) if len(plant.num) > 1 else np.array([])
    # repeated real roots come back from np.roots with small imaginary parts ((s+1)^8: ~2 %)
    if np.any(np.abs(poles.imag) > 0.05 * np.abs(poles)):
        raise ValueError("plant: the half rule needs real poles (this plant has a complex pair)")
    poles = poles.real
    integrators = int(np.sum(np.abs(poles) < 1e-12))
    lags = -poles[np.abs(poles) >= 1e-12]
    if np.any(lags < 0) or integrators > 1:
        raise ValueError("plant: the half rule needs stable poles and at most one integrator")
    if np.any(zeros.real < 0):
        raise ValueError("plant: the half rule here covers right-half-plane zeros only")
    time_constants = np.sort(1.0 / lags)[::-1]
    inverse_response = float(np.sum(1.0 / zeros.real)) if zeros.size else 0.0
    if plant.num[-1] == 0.0:
        raise ValueError("plant: a zero at s = 0 has no steady-state gain for the half rule")
    # steady-state gain G(0), or the velocity gain lim s G(s) of an integrating plant
    gain = float(plant.num[-1] / plant.den[-1 - integrators])
    delay = plant.delay + inverse_response
    if integrators:
        delay += float(np.sum(time_constants))
        return Fopdt(gain, 0.0, delay, True)
    first = float(time_constants[0])
    if time_constants.size > 1:
        second = float(time_constants[1])
        first += second / 2.0
        delay += second / 2.0 + float(np.sum(time_constants[2:]))
    return Fopdt(gain, first, delay, False)


def simc_pi(plant: Plant, tau_c: float | None = None) -> tuple[float, float]:
    """SIMC PI gains ``(Kp, Ki)`` from the half-rule model; ``tau_c`` defaults to the delay.

    >>> from sostiae_jax import as_plant
    >>> simc_pi(as_plant("exp(-s)/(s+1)"))
    (0.5, 0.5)
    """
    model = half_rule(plant)
    if model.delay <= 0.0 and (tau_c is None or tau_c <= 0.0):
        raise ValueError(
            "tau_c: the plant has no delay; give a closed-loop time constant tau_c > 0"
        )
    closed = model.delay if tau_c is None else float(tau_c)
    if model.integrating:
        kc = 1.0 / (model.gain * (closed + model.delay))
        tau_i = 4.0 * (closed + model.delay)
    else:
        kc = model.time_constant / (model.gain * (closed + model.delay))
        tau_i = min(model.time_constant, 4.0 * (closed + model.delay))
    if not (math.isfinite(kc) and math.isfinite(tau_i) and tau_i > 0):
        raise ValueError("plant: the SIMC rule gives no finite gains for this plant")
    return float(kc), float(kc / tau_i)
