"""The closed loop as a differentiable function of the gains *and* of the plant.

:func:`step_response` and :func:`criterion` take the plant as coefficient arrays (``num``,
``den``, highest power first) and a dead time, the controller as ``gains = [Kp, Ki, Kd]``, and
return the loop's response and criterion as JAX arrays: ``jax.grad``, ``jax.jacfwd``,
``jax.vmap`` and ``jax.jit`` work through them in every argument that is an array, dead time
included. :func:`expression_response` and :func:`expression_criterion` do the same for a plant
expression with named parameters (:func:`sostiae_jax.parse_expression`) and a dict of values,
so that, e.g., the sensitivity of a tuned loop's IAE to a plant time constant is one
``jax.grad``::

    expr = sj.parse_expression("k*exp(-L*s)/(T*s+1)^2", ["k", "T", "L"])
    t = np.linspace(0.0, 12.5, 1251)
    target = sj.target_response(t, 2.5, 1.0)
    iae = lambda v: expression_criterion(expr, v, gains, t, target, max_delay=0.5)
    jax.grad(iae)({"k": 1.0, "T": 1.0, "L": 0.2})  # {'L': ..., 'T': ..., 'k': ...}

How, and how accurate:

- The realisation is built inside JAX from the coefficients: the controllable canonical
  (companion) form of :func:`companion`, differentiable in every coefficient. The package's
  tuner uses a balanced realisation instead (:mod:`sostiae_jax.plant`, NumPy); the companion
  form is ill-conditioned for high orders or widely spread poles, and fine for the low orders
  of PID design (the tests compare it with python-control).
- Without a dead time the response is the exact zero-order-hold recursion of
  :func:`sostiae_jax.simulate.continuous_response` (exact at the samples for the constant
  steps).
- A dead time ``L`` need not be a whole number of grid steps here (the tuner aligns its grid to
  ``L``; a gradient in ``L`` cannot): :func:`fractional_delay_response` is the exact-delay
  kernel of :func:`sostiae_jax.simulate.delay_response` with ``L = (m + phi) h``. The delayed
  input ``w(t) = (u + d)(t - L)`` is interpolated linearly within the delay line between the
  stored samples of ``u + d``, and each step is split at ``kh + phi h``, where a stored sample
  arrives, into two exact block exponentials; so the step's jump and the ideal derivative's
  impulse arrive exactly at ``t = L``. Error O(h^2) where ``u`` is smooth between samples,
  which holds for PI and PIDF on strictly proper plants; a jump of ``u`` between samples (the
  ideal PID's response to its own impulse at ``t = L``, or a biproper plant's at ``t = L``)
  is smeared over one step when it comes back at ``2L``, an O(h) error there (measured in
  ``docs/research.md``). At whole-step delays (``phi = 0``) it is
  :func:`~sostiae_jax.simulate.delay_response` to rounding, and its gradient in ``L`` there
  is the right derivative (``phi -> 0+``), which is the derivative when ``u`` has no jump
  between samples (the ideal PID and biproper cases above move by O(h) across a whole step).
  It needs ``L >= h`` (one grid step).

Nothing here is validated once traced (coefficients and the dead time may be tracers): a zero
leading denominator coefficient gives ``nan``; ideal PID on a biproper plant is improper (use
``PIDF``). The concrete arguments (the grid, the structure) are checked with one-line
``ValueError`` s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import expm

from .controller import STRUCTURES, continuous_law, structure_flags
from .expr import PlantExpression, parse_expression
from .loop import PlantArrays, delay_loop
from .simulate import STATE_CLIP, LaneArrays, continuous_response

__all__ = [
    "companion",
    "step_response",
    "criterion",
    "expression_response",
    "expression_criterion",
    "fractional_delay_response",
]

_CRITERIA = ("iae", "ise", "itae")


def companion(num, den) -> PlantArrays:
    """The controllable canonical realisation of ``num(s)/den(s)`` (coefficients highest power
    first; ``deg num <= deg den``, ``deg den >= 1``), built with ``jax.numpy`` so that it is
    differentiable in the coefficients::

        A = [[-a1, ..., -an], [1, 0, ...], ..., [..., 1, 0]],  B = e1,
        C = [b1 - a1 b0, ..., bn - an b0],  D = b0

    with ``den / den[0] = s^n + a1 s^(n-1) + ... + an`` and ``num / den[0] = b0 s^n + ... + bn``.
    """
    num = jnp.atleast_1d(jnp.asarray(num, dtype=float))
    den = jnp.atleast_1d(jnp.asarray(den, dtype=float))
    if num.ndim != 1 or den.ndim != 1:
        raise ValueError("num, den: give 1-D coefficient arrays, highest power first")
    order = den.shape[0] - 1
    if order < 1:
        raise ValueError("den: the plant needs at least one pole (deg den >= 1)")
    if num.shape[0] > den.shape[0]:
        raise ValueError("num, den: the plant must be proper (deg num <= deg den)")
    lead = den[0]
    a = den[1:] / lead
    b = jnp.concatenate([jnp.zeros(order + 1 - num.shape[0]), num]) / lead
    d = b[0]
    matrix = jnp.zeros((order, order)).at[0].set(-a)
    if order > 1:
        matrix = matrix.at[1:, :-1].set(jnp.eye(order - 1))
    return PlantArrays(matrix, jnp.zeros(order).at[0].set(1.0), b[1:] - a * d, d)


def _transition(loop, r, tau):
    """Exact transition of ``z' = F z + G w + H r`` over ``tau`` with ``w`` linear from ``w0``
    to ``w0 + dw``, in normalised time (so that ``tau = 0`` is the identity):
    ``z(tau) = phi z + gamma_w w0 + gamma_s dw + gamma_c``."""
    ns = loop.f.shape[0]
    big = jnp.zeros((ns + 3, ns + 3))
    big = big.at[:ns, :ns].set(loop.f * tau).at[:ns, ns].set(loop.g * tau)
    big = big.at[:ns, ns + 2].set(loop.h * r * tau).at[ns, ns + 1].set(1.0)
    transition = expm(big)
    return (
        transition[:ns, :ns],
        transition[:ns, ns],
        transition[:ns, ns + 1],
        transition[:ns, ns + 2],
    )


def fractional_delay_response(lane: LaneArrays, gains, exo, n_steps: int, ring: int, delay):
    """``(y, u)``, each ``(n_steps + 1,)``, of one loop with the input dead time ``delay``
    (seconds, ``>= lane.h``, any real value: a tracer too), as in the module docstring.

    The kernel-level twin of :func:`sostiae_jax.simulate.delay_response` (same arguments, with
    ``delay`` in place of ``lane.delay_steps``); ``ring`` (static) must exceed
    ``delay / lane.h + 2``.
    """
    law = continuous_law(gains, lane.ideal, lane.filtered, lane.tf, lane.b, lane.c, xp=jnp)
    loop = delay_loop(lane.plant, law, xp=jnp)
    r, d = exo[0], exo[1]
    ns = loop.f.shape[0]
    h = lane.h
    ratio = jnp.asarray(delay, dtype=float) / h
    whole = jax.lax.stop_gradient(jnp.floor(ratio + 1e-9))
    # d phi / d L = 1/h everywhere, also where phi is held at 0 (a whole-step delay)
    phi = jax.lax.stop_gradient(jnp.maximum(ratio - whole, 0.0)) + (
        ratio - jax.lax.stop_gradient(ratio)
    )
    m = whole.astype(jnp.int32)
    at_sample = jax.lax.stop_gradient(phi) <= 0.0
    first = _transition(loop, r, phi * h)
    second = _transition(loop, r, (1.0 - phi) * h)
    impulse = loop.jump * r

    def pick(exact, between):
        """At a whole-step delay the value of ``exact`` (the sample arrives at ``kh``) with the
        derivative of ``between`` (it arrives just after): the gradient in ``L`` there is the
        right derivative, which is the derivative wherever ``u`` has no jump between samples."""
        return jnp.where(at_sample, between + jax.lax.stop_gradient(exact - between), between)

    def advance(transition, z, w0, dw):
        phi_, gamma_w, gamma_s, gamma_c = transition
        return phi_ @ z + gamma_w * w0 + gamma_s * dw + gamma_c

    def row(weights, z, w):
        return weights[:ns] @ z + weights[ns] * w + weights[ns + 1] * r

    def at(buffer, index):
        return jnp.where(index >= 0, buffer[jnp.mod(index, ring)], 0.0)

    def outputs(z, v_minus, v_plus, k):
        """``(y, u)`` at ``kh`` (right limits) and ``(u + d)(kh-)``, and ``w(kh)`` between
        samples: at a whole-step delay the sample ``j = k - m`` arrives exactly at ``kh``."""
        j = k - m
        between = phi * at(v_plus, j - 1) + (1.0 - phi) * at(v_minus, j)
        z_plus = z + jnp.where(j == 0, 1.0, 0.0) * impulse
        y = pick(row(loop.y_row, z_plus, at(v_plus, j)), row(loop.y_row, z, between))
        u = pick(row(loop.u_row, z_plus, at(v_plus, j)), row(loop.u_row, z, between))
        u_minus = pick(row(loop.u_row, z, at(v_minus, j)), row(loop.u_row, z, between))
        return y, u, u_minus, between

    def body(carry, k):
        z, v_minus, v_plus = carry
        j = k - m
        y, u, u_minus, between = outputs(z, v_minus, v_plus, k)
        slot = jnp.mod(k, ring)
        v_minus = v_minus.at[slot].set(jnp.where(k == 0, 0.0, u_minus + d))  # (u + d)(0-) = 0
        v_plus = v_plus.at[slot].set(u + d)
        # the state by the phi > 0 formulas, which at phi = 0 give the exact values (the first
        # interval is empty) and the right derivative in phi:
        # [kh, kh + phi h]: w from w(kh) to the arriving sample's left limit, then the impulse
        z_mid = advance(first, z, between, at(v_minus, j) - between)
        z_mid = z_mid + jnp.where(j == 0, 1.0, 0.0) * impulse
        # [kh + phi h, (k+1) h]: w from the arriving sample's right limit to w((k+1) h)
        start = at(v_plus, j)
        end = phi * start + (1.0 - phi) * at(v_minus, j + 1)
        z_next = advance(second, z_mid, start, end - start)
        return (jnp.clip(z_next, -STATE_CLIP, STATE_CLIP), v_minus, v_plus), (y, u)

    init = (jnp.zeros(ns), jnp.zeros(ring), jnp.zeros(ring))
    (z_last, v_minus, v_plus), (ys, us) = jax.lax.scan(body, init, jnp.arange(n_steps))
    y_last, u_last, _, _ = outputs(z_last, v_minus, v_plus, jnp.asarray(n_steps))
    return jnp.concatenate([ys, y_last[None]]), jnp.concatenate([us, u_last[None]])


def _grid(t: Any) -> tuple[float, int]:
    try:
        times = np.asarray(t, dtype=np.float64)
    except (TypeError, ValueError, jax.errors.TracerArrayConversionError):
        raise ValueError("t: give the grid as a concrete array of times (not a tracer)") from None
    if times.ndim != 1 or times.size < 2 or not np.all(np.isfinite(times)):
        raise ValueError("t: give a 1-D array of at least two finite times, e.g. 0:0.01:12.5")
    h = float(times[1] - times[0])
    if times[0] != 0.0 or h <= 0.0 or np.max(np.abs(np.diff(times) - h)) > 1e-9 * max(h, 1.0):
        raise ValueError("t: the grid must be uniform and start at 0, e.g. np.arange(n + 1) * dt")
    return h, times.size - 1


def _pow2(value: int) -> int:
    return 1 << max(0, (max(1, value) - 1).bit_length())


def _concrete(value: Any) -> float | None:
    try:
        return float(value)
    except Exception:  # noqa: BLE001 - a tracer: not known until run
        return None


def step_response(
    num,
    den,
    gains,
    t,
    *,
    structure: str = "PID",
    delay: Any = None,
    tf: Any = None,
    setpoint_weight: Any = 1.0,
    derivative_weight: Any = 1.0,
    load: bool = False,
    max_delay: float | None = None,
):
    """``(y, u)`` of the closed loop on the grid ``t`` after a unit setpoint step (``load=True``:
    a unit load step at the plant input, setpoint 0), each shaped like ``t``.

    Args:
      num, den: the plant's coefficients, highest power first (arrays or tracers).
      gains: ``[Kp, Ki, Kd]`` (``Kd`` is ignored for PI).
      t: the grid, a concrete uniform array starting at 0.
      structure: ``"PI"``, ``"PID"`` (ideal) or ``"PIDF"`` (needs ``tf``).
      delay: the input dead time in seconds; ``None`` or 0 for none, else at least one grid
        step (may be a tracer: the gradient in it is taken through the fractional delay line).
      tf, setpoint_weight, derivative_weight: the PIDF filter time constant and the 2-DOF
        weights ``b``, ``c`` (arrays or tracers).
      max_delay: a bound (s) on ``delay`` that sizes the delay line; needed only when ``delay``
        is a tracer (else the whole horizon is kept, which costs memory in reverse mode).

    Right limits at the samples: ``u[0] = u(0+)``; the ideal derivative's impulse at the step
    is not in ``u``.
    """
    if not isinstance(structure, str) or structure.upper() not in STRUCTURES:
        raise ValueError(f"structure={structure!r}: choose one of {', '.join(STRUCTURES)}")
    structure = structure.upper()
    if structure == "PIDF" and tf is None:
        raise ValueError("tf: PIDF needs a derivative filter time constant, e.g. tf=0.1")
    h, n_steps = _grid(t)
    ideal, filtered = structure_flags(structure)
    gains = jnp.asarray(gains, dtype=float)
    if gains.shape != (3,):
        raise ValueError(f"gains: give [Kp, Ki, Kd], got shape {gains.shape}")
    if structure == "PI":
        gains = gains * jnp.array([1.0, 1.0, 0.0])
    lane = LaneArrays(
        plant=companion(num, den),
        ideal=jnp.asarray(ideal),
        filtered=jnp.asarray(filtered),
        tf=jnp.asarray(tf if structure == "PIDF" else 1.0, dtype=float),
        b=jnp.asarray(setpoint_weight, dtype=float),
        c=jnp.asarray(derivative_weight, dtype=float),
        h=jnp.asarray(h),
        delay_steps=jnp.asarray(0),
        period=jnp.asarray(0.0),
    )
    exo = jnp.array([0.0, 1.0]) if load else jnp.array([1.0, 0.0])
    known = 0.0 if delay is None else _concrete(delay)
    if known is not None and known == 0.0:
        return continuous_response(lane, gains, exo, n_steps)
    if known is not None and not (math.isfinite(known) and known >= h * (1.0 - 1e-9)):
        raise ValueError(
            f"delay={known!r}: give 0 or a dead time of at least one grid step ({h:g} s)"
        )
    bound = known if max_delay is None else float(max_delay)
    if bound is None:
        bound = h * n_steps
    ring = _pow2(int(math.ceil(bound / h)) + 3)
    return fractional_delay_response(lane, gains, exo, n_steps, ring, delay)


def _check_criterion(kind: str) -> None:
    if kind not in _CRITERIA:
        raise ValueError(f"criterion={kind!r}: choose one of {', '.join(_CRITERIA)}")


def _integral(kind: str, t, y, target):
    error = jnp.asarray(target) - y
    if kind == "ise":
        integrand = error * error
    elif kind == "itae":
        integrand = jnp.asarray(t) * jnp.abs(error)
    else:
        integrand = jnp.abs(error)
    return jnp.trapezoid(integrand, jnp.asarray(t))


def criterion(num, den, gains, t, target, *, criterion: str = "iae", **options):
    """The trapezoidal IAE (default), ISE or ITAE of ``target - y`` on ``t`` after the unit
    setpoint step (``options`` as :func:`step_response`), as a differentiable scalar. ``target``
    is an array like ``t``, e.g. :func:`sostiae_jax.target_response` ``(t, ts, po)``."""
    _check_criterion(criterion)
    y, _ = step_response(num, den, gains, t, **options)
    return _integral(criterion, t, y, target)


def _expression(expression: PlantExpression | str, values: Mapping[str, Any]) -> PlantExpression:
    if isinstance(expression, PlantExpression):
        return expression
    if isinstance(expression, str):
        return parse_expression(expression, list(values))
    raise ValueError(
        f"expression: pass a PlantExpression (sostiae_jax.parse_expression) or a string, "
        f"got {type(expression).__name__}"
    )


def expression_response(
    expression: PlantExpression | str, values: Mapping[str, Any], gains, t, **options
):
    """:func:`step_response` of the plant ``expression`` (a :class:`PlantExpression` or a
    string whose parameters are the keys of ``values``) at the parameter ``values`` (floats or
    tracers: differentiate with ``jax.grad`` over the dict); the dead time is the
    expression's ``exp(-L*s)``."""
    parsed = _expression(expression, values)
    num, den, delay = parsed.evaluate(values, xp=jnp)
    if "exp" not in parsed.text:
        delay = None
    return step_response(num, den, gains, t, delay=delay, **options)


def expression_criterion(
    expression: PlantExpression | str,
    values: Mapping[str, Any],
    gains,
    t,
    target,
    *,
    criterion: str = "iae",
    **options,
):
    """:func:`criterion` of the plant ``expression`` at the parameter ``values`` (see
    :func:`expression_response`)."""
    _check_criterion(criterion)
    y, _ = expression_response(expression, values, gains, t, **options)
    return _integral(criterion, t, y, target)
