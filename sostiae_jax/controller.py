"""The controller: structures (PI, ideal PID, PIDF), 2-DOF weights and sampling, and *the* law.

Every other module gets the controller from here: the closed-loop rows of the simulators
(:mod:`sostiae_jax.loop`), the frequency responses of the margins, Ms/Mt and the penalties of the
search (:mod:`sostiae_jax.frequency`, :mod:`sostiae_jax.objective`) and the ``control`` objects
handed to the user. The law is written once, as a small state-space system, with NumPy or
``jax.numpy`` (the ``xp`` argument) and leading batch axes on every array.

=========  =========================================  =================
structure  C(s) (feedback part)                       flags (ideal, filt.)
=========  =========================================  =================
``PI``     ``Kp + Ki/s``                              (0, 0)
``PID``    ``Kp + Ki/s + Kd s`` (ideal, unfiltered)   (1, 0)
``PIDF``   ``Kp + Ki/s + Kd s/(Tf s + 1)``            (0, 1)
=========  =========================================  =================

Two degrees of freedom (MATLAB ``pid2``): ``u = Kp (b r - y) + (Ki/s)(r - y) + D(s)(c r - y)``
with setpoint weight ``b`` and derivative weight ``c`` (both 1 gives the one-DOF controller).

Continuous law, states ``xc = [xi, xf]`` (integral, derivative filter)::

    xc' = a xc + br r + by y,     u = cc . xc + dr r + dy y + kd_ideal (c r' - y')

with ``a = diag(0, -1/Tf)``, ``br = [1, c/Tf]``, ``by = [-1, -1/Tf]``, ``cc = [Ki, -Kd/Tf]``,
``dr = Kp b + c Kd/Tf``, ``dy = -(Kp + Kd/Tf)`` for PIDF (the filter terms vanish otherwise;
the filter state of PI and PID is a decoupled ``xf' = -xf``). Then ``u = F(s) r - C(s) y`` with
``C(s) = -(dy + cc (sI - a)^-1 by) + kd_ideal s`` and ``F(s) = dr + cc (sI - a)^-1 br +
c kd_ideal s``.

Sampled law (sample time ``h``; MATLAB ``pid`` with ``IFormula`` and ``DFormula``
``'BackwardEuler'``): ``I[k] = I[k-1] + Ki h e[k]``,
``D[k] = (Tf D[k-1] + Kd (e_d[k] - e_d[k-1]))/(Tf + h)``, ``u[k] = Kp e_p[k] + I[k] + D[k]``
(``Tf = 0`` for ideal PID), with ``e = r - y``, ``e_p = b r - y``, ``e_d = c r - y``. With
``g = 1/(Tf + h)`` and the states ``q = [I, w]`` of the previous sample, where
``w = Tf D - Kd e_d`` (so ``D[k] = g (w[k-1] + Kd e_d[k])``, one state for the derivative)::

    q[k] = a q[k-1] + br r + by y[k],     u[k] = cc . q[k-1] + dr r + dy y[k]

with ``a = diag(1, Tf g)``, ``br = [Ki h, -Kd h g c]``, ``by = [-Ki h, Kd h g]``, ``cc = [1, g]``,
``dr = Kp b + Ki h + Kd g c``, ``dy = -(Kp + Ki h + Kd g)``; so that
``C(z) = -(dy + cc (zI - a)^-1 by) = Kp + Ki h z/(z-1) + Kd (z-1)/((Tf+h) z - Tf)``.
Both laws are in modal form (``a`` diagonal), which keeps their frequency responses and
transfer functions one short formula each.

To add a structure: give it its flags in :data:`_FLAGS` and, if its law is new, its terms in
:func:`continuous_law` and :func:`sampled_law`. Everything else follows.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "STRUCTURES",
    "ControllerLaw",
    "continuous_law",
    "sampled_law",
    "law_for",
    "structure_flags",
    "validate_structure",
    "frequency_response",
    "high_frequency_gain",
    "controller_tf",
    "reference_tf",
]

STRUCTURES = ("PI", "PID", "PIDF")
#: (ideal derivative, filtered derivative) per structure.
_FLAGS = {"PI": (0.0, 0.0), "PID": (1.0, 0.0), "PIDF": (0.0, 1.0)}


class ControllerLaw(NamedTuple):
    """The controller as ``x' = a x + br r + by y``, ``u = cc . x + dr r + dy y`` (+ ideal term).

    Continuous (``x = [xi, xf]``) or sampled (``x = [I, w]`` of the previous sample, ``x'`` the
    next sample's); ``a`` is diagonal in both. Shapes: ``a (..., m, m)``,
    ``br, by, cc (..., m)``, the rest ``(...)``. ``kd_ideal`` is the ideal derivative's gain (0
    unless continuous ideal PID) and ``c`` the derivative weight, which scales its impulse
    ``kd_ideal c r delta(t)`` at the step.
    """

    a: Any
    br: Any
    by: Any
    cc: Any
    dr: Any
    dy: Any
    kd_ideal: Any
    c: Any


def structure_flags(structure: str) -> tuple[float, float]:
    """``(ideal, filtered)``: (0, 0) for PI, (1, 0) for ideal PID, (0, 1) for PIDF."""
    return _FLAGS[structure]


def _stack(rows, xp):
    """``rows`` (a nested list of equal-shaped arrays/scalars) -> array with trailing axes."""
    if isinstance(rows[0], list):
        return xp.stack([_stack(r, xp) for r in rows], axis=-1)
    return xp.stack([xp.asarray(r) for r in xp.broadcast_arrays(*rows)], axis=-1)


def _gains(gains, xp):
    gains = xp.asarray(gains)
    return gains[..., 0], gains[..., 1], gains[..., 2]


def continuous_law(gains, ideal, filtered, tf, b=1.0, c=1.0, xp=np) -> ControllerLaw:
    """The continuous law for ``gains = [Kp, Ki, Kd]`` (``(..., 3)``), as in the module docstring.

    ``ideal`` and ``filtered`` are the structure's flags (0/1, arrays or floats), ``tf`` the
    filter time constant (any positive value where unused), ``b``, ``c`` the 2-DOF weights.
    """
    kp, ki, kd = _gains(gains, xp)
    tf = xp.where(xp.asarray(filtered) > 0, tf, 1.0)
    kf = filtered * kd / tf
    zero = xp.zeros_like(kp + tf + b + c + ideal + filtered)
    one = zero + 1.0
    a = _stack([[zero, zero], [zero, -one / tf]], xp)
    return ControllerLaw(
        a=xp.swapaxes(a, -1, -2),
        br=_stack([one, filtered * c / tf + zero], xp),
        by=_stack([-one, -filtered / tf + zero], xp),
        cc=_stack([ki + zero, -kf + zero], xp),
        dr=kp * b + kf * c + zero,
        dy=-(kp + kf) + zero,
        kd_ideal=ideal * kd + zero,
        c=c + zero,
    )


def sampled_law(gains, ideal, filtered, tf, h, b=1.0, c=1.0, xp=np) -> ControllerLaw:
    """The sampled (backward-Euler) law of sample time ``h``, as in the module docstring.

    Ideal PID uses ``Tf = 0`` (``D[k] = Kd (e_d[k] - e_d[k-1]) / h``); PI has no derivative.
    """
    kp, ki, kd = _gains(gains, xp)
    tf = xp.where(xp.asarray(filtered) > 0, tf, 0.0)
    kd = (ideal + filtered) * kd
    g = 1.0 / (tf + h)
    zero = xp.zeros_like(kp + g + b + c)
    one = zero + 1.0
    a = _stack([[one, zero], [zero, tf * g + zero]], xp)
    return ControllerLaw(
        a=xp.swapaxes(a, -1, -2),
        br=_stack([ki * h + zero, -kd * h * g * c], xp),
        by=_stack([-ki * h + zero, kd * h * g], xp),
        cc=_stack([one, g + zero], xp),
        dr=kp * b + ki * h + kd * g * c,
        dy=-(kp + ki * h + kd * g),
        kd_ideal=zero,
        c=c + zero,
    )


def law_for(
    gains,
    structure: str,
    tf: float = 0.0,
    sample_time: float | None = None,
    b: float = 1.0,
    c: float = 1.0,
    xp=np,
) -> ControllerLaw:
    """The law of a named structure (user-layer convenience around the two laws above)."""
    ideal, filtered = structure_flags(structure)
    if sample_time:
        return sampled_law(gains, ideal, filtered, tf or 1.0, sample_time, b, c, xp)
    return continuous_law(gains, ideal, filtered, tf or 1.0, b, c, xp)


def frequency_response(law: ControllerLaw, s, xp=np):
    """``(C(s), F(s))`` at points ``s`` (``(..., K)``, complex; for a sampled law, ``s`` is z).

    ``u = F r - C y``: ``C`` is the feedback part (the ``C`` of ``L = C G``), ``F`` the part on the
    reference (``F = C`` for the one-DOF controller).
    """
    s = xp.asarray(s)
    poles = xp.diagonal(law.a, axis1=-2, axis2=-1)[..., None]  # (..., m, 1)
    resolvent = 1.0 / (s[..., None, :] - poles)  # (..., m, K)
    feedback = -(law.dy[..., None] + xp.sum((law.cc * law.by)[..., None] * resolvent, axis=-2))
    reference = law.dr[..., None] + xp.sum((law.cc * law.br)[..., None] * resolvent, axis=-2)
    kd = law.kd_ideal[..., None]
    return feedback + kd * s, reference + law.c[..., None] * kd * s


def high_frequency_gain(law: ControllerLaw, sampled: bool = False, xp=np):
    """The controller's gain ``|C|`` at the highest frequency: ``|dy|`` (``Kp + Kd/Tf`` for
    PIDF) in continuous time, ``|C(-1)|`` at the Nyquist frequency of a sampled law; ``inf``
    for the ideal (unfiltered) continuous derivative. This is what ``noise_max`` limits."""
    if sampled:
        value, _ = frequency_response(law, xp.asarray(-1.0 + 0.0j)[None], xp)
        return xp.abs(value[..., 0])
    return xp.where(law.kd_ideal != 0, xp.inf, xp.abs(law.dy))


def _polynomials(law: ControllerLaw, which: str) -> tuple[np.ndarray, np.ndarray]:
    """``(num, den)`` of ``C`` (``which="feedback"``) or ``F`` (``"reference"``) of one law.

    Exact polynomial arithmetic over the modal states; a state that the input does not reach or
    the output does not see is left out, so that, e.g., PI has no filter pole and a controller
    with ``Ki = 0`` has no pole at 0.
    """
    poles = np.diagonal(np.asarray(law.a, dtype=np.float64))
    feedback = which == "feedback"
    residues = np.asarray(law.cc, dtype=np.float64) * np.asarray(
        law.by if feedback else law.br, dtype=np.float64
    )
    keep = [i for i in range(poles.size) if residues[i] != 0.0]
    den: np.ndarray = np.array([1.0])
    for i in keep:
        den = np.polymul(den, [1.0, -poles[i]])
    num: np.ndarray = float(law.dy if feedback else law.dr) * den
    for i in keep:
        others = np.array([1.0])
        for j in keep:
            if j != i:
                others = np.polymul(others, [1.0, -poles[j]])
        num = np.polyadd(num, residues[i] * others)
    if feedback:
        num = -num
    kd = float(law.kd_ideal) * (1.0 if feedback else float(law.c))
    if kd != 0.0:
        num = np.polyadd(num, kd * np.polymul([1.0, 0.0], den))
    num = np.trim_zeros(num, "f")
    return (num if num.size else np.array([0.0])), den


def _as_tf(num: np.ndarray, den: np.ndarray, sample_time: float | None):
    import control

    if sample_time:
        return control.tf(num.tolist(), den.tolist(), sample_time)
    return control.tf(num.tolist(), den.tolist())


def controller_tf(
    kp: float,
    ki: float,
    kd: float,
    structure: str,
    tf: float = 0.0,
    sample_time: float | None = None,
):
    """The feedback part ``C`` of the controller as a ``control.TransferFunction``.

    Continuous: PI ``(Kp s + Ki)/s``; PID ``(Kd s^2 + Kp s + Ki)/s``; PIDF
    ``((Kp Tf + Kd) s^2 + (Kp + Ki Tf) s + Ki)/(Tf s^2 + s)`` up to normalisation; a term whose
    gain is 0 leaves its pole out. With ``sample_time=h``, the backward-Euler law as a discrete
    transfer function with ``dt = h``.

    >>> print(controller_tf(2.0, 1.0, 0.5, "PID").num[0][0].tolist())
    [0.5, 2.0, 1.0]
    """
    if structure not in _FLAGS:
        raise ValueError(f"structure={structure!r}: choose one of {', '.join(STRUCTURES)}")
    law = law_for(np.array([kp, ki, kd], dtype=np.float64), structure, tf, sample_time)
    return _as_tf(*_polynomials(law, "feedback"), sample_time)


def reference_tf(
    kp: float,
    ki: float,
    kd: float,
    structure: str,
    tf: float = 0.0,
    sample_time: float | None = None,
    b: float = 1.0,
    c: float = 1.0,
):
    """The part ``F`` of ``u = F r - C y`` on the reference, as a ``control.TransferFunction``
    (``Kp b + Ki/s + c D(s)``; equal to :func:`controller_tf` when ``b = c = 1``)."""
    law = law_for(np.array([kp, ki, kd], dtype=np.float64), structure, tf, sample_time, b, c)
    return _as_tf(*_polynomials(law, "reference"), sample_time)


def validate_structure(
    structure: Any, plant: Any, tf: Any, sample_time: float | None = None
) -> tuple[str, float]:
    """Check a structure against a plant; return ``(STRUCTURE, tf)`` with ``tf`` in seconds.

    Continuous ideal PID on a biproper plant makes the closed loop improper and is refused (use
    PIDF); with a dead time on a relative-degree-1 plant it gives a neutral delay loop (an
    impulse train) and is refused too. A sampled ideal PID is always proper. ``tf`` is required
    for PIDF and ignored otherwise (0).
    """
    if not isinstance(structure, str) or structure.upper() not in _FLAGS:
        raise ValueError(f"structure={structure!r}: choose one of {', '.join(STRUCTURES)}")
    structure = structure.upper()
    if structure == "PIDF":
        if tf is None:
            raise ValueError("tf: PIDF needs a derivative filter time constant, e.g. tf=0.1")
        try:
            tf_value = float(tf)
        except (TypeError, ValueError):
            raise ValueError(f"tf={tf!r}: the filter time constant must be a number") from None
        if not math.isfinite(tf_value) or tf_value <= 0.0:
            raise ValueError(f"tf={tf!r}: the filter time constant must be a positive number")
        return structure, tf_value
    if structure == "PID" and not sample_time:
        scale = max(1.0, float(abs(plant.c).max(initial=0.0) * abs(plant.b).max(initial=0.0)))
        if plant.d != 0.0:
            raise ValueError(
                "structure: ideal PID on a biproper plant (deg num = deg den) makes the closed "
                "loop improper; use structure='PIDF' with a filter time constant tf"
            )
        if plant.delay > 0.0 and abs(plant.markov1) > 1e-12 * scale:
            raise ValueError(
                "structure: ideal PID with a dead time on a relative-degree-1 plant gives a "
                "neutral delay loop; use structure='PIDF' with a filter time constant tf"
            )
    return structure, 0.0
