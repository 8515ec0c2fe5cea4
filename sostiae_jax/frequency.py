"""The frequency grid and every frequency-domain figure of the loop, batched over cases (NumPy).

The loop of case ``b`` is ``L = R e^{-j w tau}``, a rational part ``R`` times a pure delay:

- continuous: ``R(s) = C(s) G(s)`` at ``s = j w`` (or any complex ``s``), ``tau`` the plant's
  dead time ``L``;
- sampled (controller of period ``h``, zero-order hold): ``R = C(z) G_zoh(z)`` on
  ``z = e^{j w h}``, ``0 < w <= pi/h``, ``tau = m h`` for a dead time of ``m`` whole samples
  (``z^{-m} = e^{-j w m h}``). ``G_zoh(z) = Cp (zI - Phi)^{-1} Gamma + Dp`` is kept in the delta
  form ``z = 1 + h delta``: ``G_zoh = Cp (delta I - A_d)^{-1} B_d + Dp`` with
  ``A_d = A E / h``, ``B_d = E B / h`` and ``E = int_0^h e^{A t} dt`` (one ``expm`` of
  ``[[A, I], [0, 0]] h`` per case); its polynomials in ``delta`` have roots near the continuous
  poles, so Horner evaluation stays as accurate as in ``s`` at low frequency, where the
  polynomials in ``z`` lose ``n log10(1 / (w h))`` digits.

``C`` is :func:`sostiae_jax.controller.frequency_response` of the case's law (the one law of the
package), plant polynomials are padded with leading zeros to one length and evaluated by a
batched Horner scheme. ``S = 1/(1 + L)``, ``T = L/(1 + L)``.

The grid (one lattice): ``w = 10^(j / P) / Ts`` for integers ``j``, ``P = 100`` points per decade,
``Ts`` the case's settling-time spec. Every use takes a span of it (measured on the paper's
Table 1 and Astrom loops and the loops of ``tests/test_frequency.py``):

==================  ====================  =====================================================
use                 span (w Ts)           why
==================  ====================  =====================================================
margins, Ms, Mt     1e-3 .. 1e3, 601 pts  the crossovers and peaks of those loops lie in
                                          0.02 .. 40; with their gains scaled by 1e-2 .. 1e2,
                                          in 0.02 .. 360 (a sampled case stops at ``pi/h``)
Nyquist test        1e-9 .. 1e5, 1401     below: the contour ``Re s = 1e-7/Ts`` turns by
                    pts and ``w = 0``     -90 deg per integrator over 1e-9 .. 1e-5 (two decades
                                          either side of 1e-7); above: ``|L|`` must be under
                                          0.5 over the last decade, and PIDF with
                                          ``Kd/Tf = 200`` on ``e^{-0.5 s}/(s+1)`` (``Ts = 1``)
                                          keeps ``|L| >= 0.5`` up to 390
search penalty      1e-2 .. 1e2, every    the Ms peaks of those loops lie in 1.3 .. 23
                    k-th point
==================  ====================  =====================================================

The grid only brackets. Crossings between two points are refined by the Illinois (regula falsi)
method on the exact function. The peaks of ``|S|`` and ``|T|`` are refined by 40 golden-section
steps on the exact function around the grid's largest local maxima. Where ``R`` changes by more
than pi/4 in phase or a factor 1.65 in magnitude between two points (a lightly damped pole or
zero pair), the interval is cut 16-fold first (up to 4 times). A pure delay is exact at any
frequency: its phase is added analytically, the phase crossings are enumerated per interval
however fast it turns, and the peaks of ``|S|``, ``|T|`` are also searched near them (where they
sit once the delay turns faster than the lattice). ``Ms`` and ``Mt`` are sups over all
frequencies: the limits at ``w -> 0`` and ``w -> inf`` count (``|T(0)| = 1`` with an integrator).

Accuracy achieved: continuous margins agree with ``control.stability_margins(method="poly")``
(exact polynomial roots) to 6e-14 (PM, deg) and 1e-14 relative (GM, crossovers, Ms).
Sampled margins agree with a brentq solve on an independent ZOH (SciPy ``expm``, linear solve)
to 1e-12; python-control's own discrete figures are good to 1e-8 at best here. Ms of a
``zeta = 0.01`` loop whose peak falls between lattice points (the grid alone is 7.5 % low) comes
out to 4e-15. Margins from ``P`` = 25, 50, 100, 200 agree with ``P = 800`` to 8e-13 on 256-case
batches (continuous, sampled, with a dead time). Peak *frequencies* are good to about 1e-7
relative only, as a flat maximum allows. Measured on 2 cores, 256 delay-free cases take about
50 ms (continuous) or 65 ms (sampled) for :func:`margins`, about 0.13 s for :func:`nyquist_stable`.

The figures live in :mod:`sostiae_jax.margins` (gain and phase margins, delay margin, Ms, Mt)
and :mod:`sostiae_jax.nyquist` (closed-loop stability on the exact delay); this module holds the
grid and the loop's frequency response they share.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeVar

import numpy as np

from .controller import (
    ControllerLaw,
    continuous_law,
    frequency_response,
    sampled_law,
    structure_flags,
)
from .plant import Plant, as_plant

__all__ = [
    "POINTS_PER_DECADE",
    "LoopFrequency",
    "frequency_grid",
    "penalty_grid",
    "controller_laws",
    "loop_frequency",
    "loop_response",
    "loop_at",
    "sensitivity",
    "complementary_sensitivity",
    "loop_of_cases",
]

#: Points per decade of the package's one frequency lattice.
POINTS_PER_DECADE = 100
#: Spans (log10 of w Ts) of the lattice for each use (see the module docstring).
MARGIN_DECADES = (-3.0, 3.0)
NYQUIST_DECADES = (-9.0, 5.0)
PENALTY_DECADES = (-2.0, 2.0)

_F = TypeVar("_F", bound=Callable[..., Any])


def _quiet(func: _F) -> _F:
    """Run ``func`` without floating-point warnings: poles on the grid, zero or non-finite
    gains give inf/NaN values that the figures mask explicitly (never report)."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with np.errstate(all="ignore"):
            return func(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


_GOLDEN_STEPS = 40
#: ``min |1 + L|`` on the Nyquist contour below which the test is not conclusive.
_MARGINAL = 1e-6
_ROOT_STEPS = 60

# --------------------------------------------------------------------------------------------
# the grid


def _lattice_indices(points_per_decade: int, low: float, high: float) -> np.ndarray:
    return np.arange(int(round(low * points_per_decade)), int(round(high * points_per_decade)) + 1)


def frequency_grid(
    ts,
    points_per_decade: int = POINTS_PER_DECADE,
    low: float = MARGIN_DECADES[0],
    high: float = MARGIN_DECADES[1],
) -> np.ndarray:
    """The lattice ``w = 10^(j / points_per_decade) / Ts`` for ``low <= j / P <= high``.

    ``ts`` (``(B,)`` or a scalar, seconds) is each case's settling-time spec; returns ``(B, K)``
    frequencies in rad/s, increasing, ``K = (high - low) P + 1``. Spans of the same lattice
    (same ``P``) share their points exactly.

    >>> frequency_grid(np.array([1.0, 10.0]), 1, -1, 1).tolist()
    [[0.1, 1.0, 10.0], [0.01, 0.1, 1.0]]
    """
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    exponents = _lattice_indices(points_per_decade, low, high) / points_per_decade
    return 10.0 ** exponents[None, :] / ts[:, None]


def penalty_grid(ts, points: int = 201, points_per_decade: int = POINTS_PER_DECADE) -> np.ndarray:
    """At most ``points`` lattice frequencies over ``1e-2/Ts .. 1e2/Ts``: every ``k``-th point of
    :func:`frequency_grid` from ``1e-2/Ts``, with ``k = ceil((4 P) / (points - 1))``.

    Returns ``(B, K')`` rad/s. With the default ``P = 200``, ``points = 201`` takes every 4th
    point (201 points, both ends included); ``points = 300`` every 3rd (267 points).
    """
    indices = _lattice_indices(points_per_decade, *PENALTY_DECADES)
    stride = max(1, math.ceil((indices.size - 1) / max(points - 1, 1)))
    exponents = indices[::stride] / points_per_decade
    ts = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    return 10.0 ** exponents[None, :] / ts[:, None]


# --------------------------------------------------------------------------------------------
# the loop


class LoopFrequency(NamedTuple):
    """The batched loop ``L = R e^{-j w tau}`` of the module docstring (``B`` cases).

    Attributes:
      num, den: ``(B, P)`` the plant's polynomials, highest power first, padded with leading
        zeros: in ``s`` for a continuous case, in ``delta = (z - 1)/h`` (the ZOH plant) for a
        sampled one.
      plant_num, plant_den: ``(B, P)`` the continuous plant ``G(s)`` (padded; ``den`` monic).
      delay: ``(B,)`` seconds, the loop's pure delay ``tau``: the dead time ``L`` (continuous)
        or ``m h`` (sampled, ``m = round(L / h)`` whole samples).
      law: the controller (:class:`sostiae_jax.controller.ControllerLaw`, batch axis ``B``):
        a continuous law for continuous cases, a sampled one for sampled cases.
      sample_time: ``(B,)`` seconds, 0 for a continuous case.
    """

    num: np.ndarray
    den: np.ndarray
    plant_num: np.ndarray
    plant_den: np.ndarray
    delay: np.ndarray
    law: ControllerLaw
    sample_time: np.ndarray

    @property
    def batch(self) -> int:
        """The number of cases ``B``."""
        return int(self.delay.shape[0])

    @property
    def sampled(self) -> np.ndarray:
        """``(B,)`` bool: True where the controller is sampled."""
        return self.sample_time > 0.0

    @property
    def finite(self) -> np.ndarray:
        """``(B,)`` bool: every coefficient of the case finite (else no figure is defined)."""
        ok = np.all(np.isfinite(self.num), axis=1) & np.all(np.isfinite(self.den), axis=1)
        for value in self.law:
            value = np.asarray(value)
            ok &= np.all(np.isfinite(value.reshape(value.shape[0], -1)), axis=1)
        return ok & np.isfinite(self.delay)


def _pad(polynomials: Sequence[np.ndarray], length: int) -> np.ndarray:
    out = np.zeros((len(polynomials), length))
    for row, poly in zip(out, polynomials, strict=True):
        row[length - len(poly) :] = poly
    return out


def _poly_from_roots(roots: np.ndarray) -> np.ndarray:
    """``(..., n)`` roots -> ``(..., n + 1)`` real monic coefficients, highest power first."""
    coefficients = np.zeros(roots.shape[:-1] + (roots.shape[-1] + 1,), dtype=complex)
    coefficients[..., 0] = 1.0
    for i in range(roots.shape[-1]):
        shifted = coefficients[..., : i + 1] * roots[..., i : i + 1]
        coefficients[..., 1 : i + 2] -= shifted
    return coefficients.real


_PADE13 = (
    64764752532480000.0,
    32382376266240000.0,
    7771770303897600.0,
    1187353796428800.0,
    129060195264000.0,
    10559470521600.0,
    670442572800.0,
    33522128640.0,
    1323241920.0,
    40840800.0,
    960960.0,
    16380.0,
    182.0,
    1.0,
)
_THETA13 = 5.371920351148152


def _expm(a: np.ndarray) -> np.ndarray:
    """``e^a`` for a stack ``(G, n, n)``: scaling and squaring with the degree-13 Pade
    approximant (Higham 2005, the method of ``scipy.linalg.expm``), batched in NumPy.

    (``scipy.linalg.expm`` on stacks was measured at 8 ms per small matrix once ``jax`` is
    imported, on 2 cores: its BLAS threads contend with XLA's; this takes 0.1 ms.)
    """
    n = a.shape[-1]
    norm = np.max(np.sum(np.abs(a), axis=-2), axis=-1)
    squarings = np.ceil(np.log2(np.maximum(norm, 1e-300) / _THETA13))
    squarings = np.clip(squarings, 0, 1000).astype(int)
    a = a / (2.0**squarings)[:, None, None]
    b = _PADE13
    eye = np.eye(n)
    a2 = a @ a
    a4 = a2 @ a2
    a6 = a4 @ a2
    u = a @ (
        a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4 + b[3] * a2 + b[1] * eye
    )
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 + b[0] * eye
    r = np.linalg.solve(v - u, v + u)
    for k in range(int(squarings.max(initial=0))):
        r = np.where((k < squarings)[:, None, None], r @ r, r)
    return r


def _zoh_delta(plants: Sequence[Plant], h: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The ZOH plant in the delta form, ``(num, den)`` in ``delta`` per plant (period ``h``).

    Plants of one order are done together: one batched :func:`_expm` of ``[[A, I], [0, 0]] h`` gives
    ``E = int_0^h e^{A t} dt``, then ``A_d = A E / h``, ``B_d = E B / h``,
    ``den = det(delta I - A_d)``, ``num = det(delta I - A_d + B_d Cp) - den + Dp den``.
    """
    out: list[Any] = [None] * len(plants)
    orders = np.array([p.order for p in plants])
    for order in np.unique(orders):
        members = np.nonzero(orders == order)[0]
        n = int(order)
        group = [plants[int(i)] for i in members]
        a = np.stack([p.a for p in group])
        b = np.stack([p.b for p in group])
        c = np.stack([p.c for p in group])
        d = np.array([p.d for p in group])
        hh = h[members][:, None, None]
        block = np.zeros((members.size, 2 * n, 2 * n))
        block[:, :n, :n] = a * hh
        block[:, :n, n:] = np.eye(n) * hh
        e = _expm(block)[:, :n, n:]
        a_d = a @ e / hh
        b_d = np.einsum("gij,gj->gi", e, b) / hh[:, :, 0]
        den = _poly_from_roots(np.linalg.eigvals(a_d))
        closed = _poly_from_roots(np.linalg.eigvals(a_d - b_d[:, :, None] * c[:, None, :]))
        num = closed - den + d[:, None] * den
        for k, i in enumerate(members):
            out[i] = (num[k], den[k])
    return out


def _broadcast_law(law: ControllerLaw, batch: int) -> ControllerLaw:
    fields = []
    for name, value in zip(ControllerLaw._fields, law, strict=True):
        value = np.asarray(value, dtype=np.float64)
        trailing = {"a": 2, "br": 1, "by": 1, "cc": 1}.get(name, 0)
        shape = value.shape[: value.ndim - trailing]
        if shape not in ((), (batch,)):
            raise ValueError(f"law.{name}: batch shape {shape}, expected ({batch},)")
        fields.append(np.broadcast_to(value, (batch,) + value.shape[value.ndim - trailing :]))
    return ControllerLaw(*fields)


def controller_laws(gains, ideal, filtered, tf, sample_time=0.0, b=1.0, c=1.0) -> ControllerLaw:
    """One law per case: :func:`~sostiae_jax.controller.continuous_law` where
    ``sample_time == 0`` and :func:`~sostiae_jax.controller.sampled_law` elsewhere.

    ``gains (B, 3)`` = ``[Kp, Ki, Kd]``; ``ideal``, ``filtered`` the structure flags (0/1),
    ``tf`` the filter time constant (s), ``sample_time`` (s), ``b``, ``c`` the 2-DOF weights,
    each ``(B,)`` or a scalar.
    """
    gains = np.asarray(gains, dtype=np.float64)
    h = np.broadcast_to(np.asarray(sample_time, dtype=np.float64), gains.shape[:-1])
    continuous = continuous_law(gains, ideal, filtered, tf, b, c)
    sampled = sampled_law(gains, ideal, filtered, tf, np.where(h > 0, h, 1.0), b, c)
    fields = []
    for cont, samp in zip(continuous, sampled, strict=True):
        cont, samp = np.asarray(cont), np.asarray(samp)
        pick = (h > 0).reshape(h.shape + (1,) * (cont.ndim - h.ndim))
        fields.append(np.where(pick, samp, cont))
    return ControllerLaw(*fields)


@_quiet
def loop_frequency(plants: Sequence[Any], law: ControllerLaw, sample_time=0.0) -> LoopFrequency:
    """The :class:`LoopFrequency` of ``B`` plants under a batched law.

    ``plants``: ``B`` :class:`~sostiae_jax.plant.Plant` (or anything
    :func:`~sostiae_jax.plant.as_plant` takes), each with its dead time; ``law``: a
    ``ControllerLaw`` with batch axis ``B`` (or none, shared), e.g. from
    :func:`controller_laws`; ``sample_time``: ``(B,)`` or a scalar, seconds, 0 for continuous.
    A sampled case's dead time is taken as ``round(L / h)`` samples. The ZOH matrices are built
    here, once per case (batched by plant order).
    """
    plants = [p if isinstance(p, Plant) else as_plant(p) for p in plants]
    batch = len(plants)
    h = np.broadcast_to(np.asarray(sample_time, dtype=np.float64), (batch,)).copy()
    h = np.where(np.isfinite(h) & (h > 0), h, 0.0)
    delay = np.array([p.delay for p in plants], dtype=np.float64)
    steps = np.where(h > 0, np.round(delay / np.where(h > 0, h, 1.0)), 0.0)
    tau = np.where(h > 0, steps * h, delay)
    nums = [p.num for p in plants]
    dens = [p.den for p in plants]
    eval_nums, eval_dens = list(nums), list(dens)
    sampled = np.nonzero(h > 0)[0]
    if sampled.size:
        for i, (num, den) in zip(
            sampled, _zoh_delta([plants[i] for i in sampled], h[sampled]), strict=True
        ):
            eval_nums[i], eval_dens[i] = num, den
    length = max(len(p) for p in dens + eval_dens)
    return LoopFrequency(
        num=_pad(eval_nums, length),
        den=_pad(eval_dens, length),
        plant_num=_pad(nums, length),
        plant_den=_pad(dens, length),
        delay=tau,
        law=_broadcast_law(law, batch),
        sample_time=h,
    )


def _subset(loop: LoopFrequency, cases: np.ndarray) -> LoopFrequency:
    """The loop of the cases ``cases`` (an index array, repeats allowed)."""
    return LoopFrequency(
        num=loop.num[cases],
        den=loop.den[cases],
        plant_num=loop.plant_num[cases],
        plant_den=loop.plant_den[cases],
        delay=loop.delay[cases],
        law=ControllerLaw(*(np.asarray(f)[cases] for f in loop.law)),
        sample_time=loop.sample_time[cases],
    )


def _horner(coefficients: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``sum_k c[..., k] x^(P-1-k)`` with ``c (B, P)`` and ``x (B, K)``."""
    acc = np.broadcast_to(coefficients[:, :1], x.shape).astype(x.dtype)
    for k in range(1, coefficients.shape[1]):
        acc = acc * x + coefficients[:, k : k + 1]
    return acc


def _horner_jw(coefficients: np.ndarray, omega: np.ndarray) -> np.ndarray:
    """``p(j w)`` for real ``c (B, P)`` and ``omega (B, K)``, in real arithmetic: with
    ``u = -w^2``, ``p(j w) = E(u) + j w O(u)`` (``E``, ``O`` the even and odd parts)."""
    ascending = coefficients[:, ::-1]
    u = -omega * omega

    def real_horner(part: np.ndarray) -> np.ndarray:
        if part.shape[1] == 0:
            return np.zeros_like(u)
        acc = np.broadcast_to(part[:, -1:], u.shape)
        for k in range(part.shape[1] - 2, -1, -1):
            acc = acc * u + part[:, k : k + 1]
        return acc

    return real_horner(ascending[:, 0::2]) + 1j * omega * real_horner(ascending[:, 1::2])


def _continuous_rational(loop: LoopFrequency, omega: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        feedback, _ = frequency_response(loop.law, 1j * omega)
        return feedback * (_horner_jw(loop.num, omega) / _horner_jw(loop.den, omega))


def _sampled_rational(loop: LoopFrequency, omega: np.ndarray) -> np.ndarray:
    h = loop.sample_time[:, None]
    half = 0.5 * omega * h
    rotation = np.exp(1j * half)
    delta = (2j / h) * np.sin(half) * rotation  # (z - 1)/h without cancellation
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        feedback, _ = frequency_response(loop.law, rotation * rotation)
        return feedback * (_horner(loop.num, delta) / _horner(loop.den, delta))


def _rational(loop: LoopFrequency, omega: np.ndarray) -> np.ndarray:
    """``R`` at real frequencies ``omega (B, K)`` (rad/s): ``C G`` at ``j w`` (continuous
    cases) or on ``z = e^{j w h}`` (sampled cases)."""
    omega = np.asarray(omega, dtype=np.float64)
    sampled = loop.sample_time > 0
    if not np.any(sampled):
        return _continuous_rational(loop, omega)
    if np.all(sampled):
        return _sampled_rational(loop, omega)
    out = np.empty(omega.shape, dtype=complex)
    for part, evaluate in ((~sampled, _continuous_rational), (sampled, _sampled_rational)):
        cases = np.nonzero(part)[0]
        out[cases] = evaluate(_subset(loop, cases), omega[cases])
    return out


def loop_response(loop: LoopFrequency, omega) -> np.ndarray:
    """``L(j w)`` (continuous) or ``L(e^{j w h})`` (sampled), complex ``(B, K)`` for
    ``omega (B, K)`` rad/s, the exact delay included."""
    omega = np.asarray(omega, dtype=np.float64)
    return _rational(loop, omega) * np.exp(-1j * omega * loop.delay[:, None])


def loop_at(loop: LoopFrequency, s) -> np.ndarray:
    """``L(s) = C(s) G(s) e^{-s L}`` at complex points ``s (B, K)`` (continuous cases only)."""
    s = np.asarray(s, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        feedback, _ = frequency_response(loop.law, s)
        g = _horner(loop.num, s) / _horner(loop.den, s)
        return feedback * g * np.exp(-s * loop.delay[:, None])


def sensitivity(loop: LoopFrequency, omega) -> np.ndarray:
    """``S = 1/(1 + L)`` at ``omega (B, K)`` rad/s, complex ``(B, K)``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / (1.0 + loop_response(loop, omega))


def complementary_sensitivity(loop: LoopFrequency, omega) -> np.ndarray:
    """``T = L/(1 + L)`` at ``omega (B, K)`` rad/s, complex ``(B, K)``."""
    value = loop_response(loop, omega)
    with np.errstate(divide="ignore", invalid="ignore"):
        return value / (1.0 + value)


def _loop_at_infinity(loop: LoopFrequency) -> tuple[np.ndarray, np.ndarray]:
    """``(L(inf) (B,), proper (B,))`` for continuous loops: 0 for a strictly proper loop,
    ``-dy G(inf)`` for a biproper plant, ``Kd b1`` for ideal PID on relative degree 1;
    ``proper`` is False for ideal PID on a biproper plant."""
    num, den = loop.num, loop.den
    rows = np.arange(loop.batch)
    num_lead = np.argmax(num != 0.0, axis=1)
    den_lead = np.argmax(den != 0.0, axis=1)
    relative = num_lead - den_lead
    ratio = num[rows, num_lead] / den[rows, den_lead]
    ideal = np.asarray(loop.law.kd_ideal) != 0.0
    limit = np.where(relative == 0, -np.asarray(loop.law.dy) * ratio, 0.0)
    limit = np.where(ideal & (relative == 1), np.asarray(loop.law.kd_ideal) * ratio, limit)
    limit = np.where(np.any(num != 0.0, axis=1), limit, 0.0)
    proper = ~(ideal & (relative == 0))
    return limit, proper


@_quiet
def loop_of_cases(cases: Sequence[Any], gains) -> LoopFrequency:
    """The :class:`LoopFrequency` of ``B`` validated cases (``sostiae_jax.case.Case``, or any
    object with ``plant``, ``structure``, ``tf``, ``sample_time``, ``setpoint_weight`` and
    ``derivative_weight``) under ``gains (B, 3)`` = ``[Kp, Ki, Kd]``."""
    gains = np.atleast_2d(np.asarray(gains, dtype=np.float64))
    flags = np.array([structure_flags(case.structure) for case in cases]).reshape(-1, 2)
    tf = np.array([case.tf or 1.0 for case in cases], dtype=np.float64)
    h = np.array([case.sample_time or 0.0 for case in cases], dtype=np.float64)
    b = np.array([case.setpoint_weight for case in cases], dtype=np.float64)
    c = np.array([case.derivative_weight for case in cases], dtype=np.float64)
    law = controller_laws(gains, flags[:, 0], flags[:, 1], tf, h, b, c)
    return loop_frequency([case.plant for case in cases], law, h)
