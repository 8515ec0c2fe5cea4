"""The target response: a second-order system from a settling time and an overshoot.

This is the first stage of the SOSTIAE pipeline (paper section 2.2, eqs. 1-3). Everything here is
plain NumPy: the target is computed once per case, in float64, before the jitted search starts.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "damping_ratio",
    "natural_frequency",
    "target_tf",
    "target_response",
    "resample_target",
]


def damping_ratio(po: float) -> float:
    """Damping ratio of a second-order system with percent overshoot ``po`` (eq. 1).

    ``zeta = -ln(PO/100) / sqrt(pi^2 + ln^2(PO/100))``. ``po`` is in percent and must lie in
    [0, 100). ``po = 0`` gives ``zeta = 1`` (critically damped), the limit of eq. (1) as PO -> 0.

    >>> round(damping_ratio(1.0), 6)
    0.826085
    >>> damping_ratio(0.0)
    1.0
    """
    po = float(po)
    if not math.isfinite(po) or po < 0.0 or po >= 100.0:
        raise ValueError(f"po={po!r}: percent overshoot must lie in [0, 100); pass e.g. po=5.0")
    if po == 0.0:
        return 1.0
    log_po = math.log(po / 100.0)
    return -log_po / math.sqrt(math.pi**2 + log_po**2)


def natural_frequency(ts: float, zeta: float) -> float:
    """Natural frequency ``wn = 4 / (zeta Ts)`` in rad/s (eq. 2, the 2 % band rule).

    ``ts`` is the settling time in seconds (> 0).
    """
    ts = float(ts)
    if not math.isfinite(ts) or ts <= 0.0:
        raise ValueError(f"ts={ts!r}: settling time must be a positive number of seconds")
    return 4.0 / (zeta * ts)


def target_tf(ts: float, po: float):
    """The target ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` as a ``control.TransferFunction`` (eq. 3).

    >>> tf = target_tf(2.5, 1.0)
    >>> [round(float(c), 4) for c in tf.den[0][0]]
    [1.0, 3.2, 3.7514]
    """
    import control

    zeta = damping_ratio(po)
    wn = natural_frequency(ts, zeta)
    return control.tf([wn**2], [1.0, 2.0 * zeta * wn, wn**2])


def target_response(t: np.ndarray, ts: float, po: float) -> np.ndarray:
    """Unit-step response of the eq. (3) target at times ``t`` (seconds), in closed form.

    Underdamped (``po > 0``): ``1 - exp(-zeta wn t) (cos(wd t) + zeta/sqrt(1-zeta^2) sin(wd t))``;
    critically damped (``po = 0``): ``1 - (1 + wn t) exp(-wn t)``.
    Returns an array of the shape of ``t``.
    """
    t = np.asarray(t, dtype=np.float64)
    zeta = damping_ratio(po)
    wn = natural_frequency(ts, zeta)
    if zeta >= 1.0:
        return 1.0 - (1.0 + wn * t) * np.exp(-wn * t)
    wd = wn * math.sqrt(1.0 - zeta**2)
    decay = np.exp(-zeta * wn * t)
    return 1.0 - decay * (np.cos(wd * t) + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t))


def resample_target(t_target: np.ndarray, y_target: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Resample a user target trajectory (the paper's second path) onto the grid ``t``.

    ``t_target`` must be strictly increasing, start at or before 0 and end at or after ``t[-1]``;
    values are interpolated linearly (any sampling is allowed).
    """
    t_target = np.asarray(t_target, dtype=np.float64).ravel()
    y_target = np.asarray(y_target, dtype=np.float64).ravel()
    if t_target.size < 2 or t_target.size != y_target.size:
        raise ValueError(
            "target: time and value arrays must have the same length, at least 2; "
            f"got {t_target.size} and {y_target.size}"
        )
    if not (np.all(np.isfinite(t_target)) and np.all(np.isfinite(y_target))):
        raise ValueError("target: time and value arrays must be finite; remove NaN/inf samples")
    if np.any(np.diff(t_target) <= 0.0):
        raise ValueError("target: time samples must be strictly increasing; sort them first")
    t = np.asarray(t, dtype=np.float64)
    if t_target[0] > t[0] + 1e-12 or t_target[-1] < t[-1] - 1e-9:
        raise ValueError(
            f"target: samples span [{t_target[0]:g}, {t_target[-1]:g}] s but the tuning grid "
            f"spans [{t[0]:g}, {t[-1]:g}] s; give samples from t = 0 to the horizon"
        )
    return np.interp(t, t_target, y_target)
