"""Controller structures: PI, ideal PID (the paper's) and PID with a filtered derivative.

=========  ============================================  ==================
structure  C(s)                                          derivative mode
=========  ============================================  ==================
``PI``     ``Kp + Ki/s``                                 0 (none, Kd = 0)
``PID``    ``Kp + Ki/s + Kd s`` (ideal, unfiltered)      1 (ideal)
``PIDF``   ``Kp + Ki/s + Kd s/(Tf s + 1)``, Tf given     2 (filtered)
=========  ============================================  ==================

To add a structure: give it a mode here, its closed-loop rows in
:func:`sostiae_jax.simulate.closed_loop_rows`, and its transfer function in :func:`controller_tf`.
"""

from __future__ import annotations

import math

import control

from .plant import Plant

__all__ = ["STRUCTURES", "derivative_mode", "validate_structure", "controller_tf"]

STRUCTURES = ("PI", "PID", "PIDF")
_MODES = {"PI": 0, "PID": 1, "PIDF": 2}


def derivative_mode(structure: str) -> int:
    """0 for PI, 1 for ideal PID, 2 for PIDF."""
    return _MODES[structure]


def validate_structure(structure: str, plant: Plant, tf: float | None) -> tuple[str, float]:
    """Check a structure against a plant; return ``(STRUCTURE, tf)`` with ``tf`` in seconds.

    Ideal PID on a biproper plant makes the closed loop improper and is refused (use PIDF);
    ideal PID with a dead time on a relative-degree-1 plant gives a neutral delay loop (an
    impulse train) and is refused too. ``tf`` is required for PIDF and ignored otherwise (0).
    """
    if not isinstance(structure, str) or structure.upper() not in _MODES:
        raise ValueError(f"structure={structure!r}: choose one of {', '.join(STRUCTURES)}")
    structure = structure.upper()
    if structure == "PIDF":
        if tf is None:
            raise ValueError("tf: PIDF needs a derivative filter time constant, e.g. tf=0.1")
        tf_value = float(tf)
        if not math.isfinite(tf_value) or tf_value <= 0.0:
            raise ValueError(f"tf={tf!r}: the filter time constant must be a positive number")
        return structure, tf_value
    if structure == "PID":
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


def controller_tf(kp: float, ki: float, kd: float, structure: str, tf: float = 0.0):
    """The controller as a ``control.TransferFunction``.

    PI: ``(Kp s + Ki)/s``; PID: ``(Kd s^2 + Kp s + Ki)/s``;
    PIDF: ``((Kp Tf + Kd) s^2 + (Kp + Ki Tf) s + Ki) / (Tf s^2 + s)``. With ``Ki = 0`` the
    integrator is left out (``Kp``, ``Kd s + Kp``, ``((Kp Tf + Kd) s + Kp)/(Tf s + 1)``), so the
    closed loop has no spurious pole at 0.

    >>> print(controller_tf(2.0, 1.0, 0.5, "PID").num[0][0].tolist())
    [0.5, 2.0, 1.0]
    """
    if structure not in _MODES:
        raise ValueError(f"structure={structure!r}: choose one of {', '.join(STRUCTURES)}")
    if ki == 0.0:
        if structure == "PI":
            return control.tf([kp], [1.0])
        if structure == "PID":
            return control.tf([kd, kp], [1.0])
        return control.tf([kp * tf + kd, kp], [tf, 1.0])
    if structure == "PI":
        return control.tf([kp, ki], [1.0, 0.0])
    if structure == "PID":
        return control.tf([kd, kp, ki], [1.0, 0.0])
    return control.tf([kp * tf + kd, kp + ki * tf, ki], [tf, 1.0, 0.0])
