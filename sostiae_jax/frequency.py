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
    "Margins",
    "NyquistResult",
    "frequency_grid",
    "penalty_grid",
    "controller_laws",
    "loop_frequency",
    "loop_response",
    "loop_at",
    "sensitivity",
    "complementary_sensitivity",
    "margins",
    "nyquist_stable",
    "loop_of_cases",
    "margins_of_cases",
    "nyquist_of_cases",
    "case_margins",
    "case_nyquist_stable",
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


# --------------------------------------------------------------------------------------------
# refinement on flat lists of candidates (case index per candidate)

Flat = Callable[[np.ndarray], np.ndarray]


def _illinois(func: Flat, a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray):
    """A root of ``func`` in each bracket ``[a, b]`` (``fa fb <= 0``), by the Illinois method.

    ``func`` maps ``(M,)`` points to ``(M,)`` values; returns the roots ``(M,)``.
    """
    a, b, fa, fb = (np.array(v, dtype=np.float64) for v in (a, b, fa, fb))
    at_start = fa == 0
    start = a.copy()
    for _ in range(_ROOT_STEPS):
        width = np.abs(b - a)
        active = (fb != 0) & (width > 1e-15 * (1.0 + np.abs(b)))
        if not np.any(active):
            break
        denominator = fb - fa
        with np.errstate(divide="ignore", invalid="ignore"):
            c = b - fb * (b - a) / denominator
        inside = np.isfinite(c) & (c > np.minimum(a, b)) & (c < np.maximum(a, b))
        c = np.where(inside, c, 0.5 * (a + b))
        c = np.where(active, c, b)
        fc = np.where(active, func(c), fb)
        fc = np.where(np.isfinite(fc), fc, fb)  # a pole: shrink towards a
        flip = active & (np.sign(fc) * np.sign(fb) < 0)
        a, fa = np.where(flip, b, a), np.where(flip, fb, np.where(active, 0.5 * fa, fa))
        b, fb = np.where(active, c, b), np.where(active, fc, fb)
    return np.where(at_start, start, b)  # b: the latest iterate (fa is scaled by Illinois)


def _golden_max(func: Flat, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A local maximum of ``func`` on each ``[a, b]`` by golden-section search;
    returns ``(x, value)``, ``(M,)`` each."""
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = np.array(a, dtype=np.float64), np.array(b, dtype=np.float64)
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = func(c), func(d)
    for _ in range(_GOLDEN_STEPS):
        left = ~(fd > fc)  # the maximum lies in [a, d]
        b = np.where(left, d, b)
        a = np.where(left, a, c)
        new = np.where(left, b - ratio * (b - a), a + ratio * (b - a))
        fnew = func(new)
        c, fc, d, fd = (
            np.where(left, new, d),
            np.where(left, fnew, fd),
            np.where(left, c, new),
            np.where(left, fc, fnew),
        )
        # keep c <= d
        swap = c > d
        c, d = np.where(swap, d, c), np.where(swap, c, d)
        fc, fd = np.where(swap, fd, fc), np.where(swap, fc, fd)
    best = fd > fc
    return np.where(best, d, c), np.where(best, fd, fc)


def _best_per_case(cases: np.ndarray, key: np.ndarray, batch: int) -> np.ndarray:
    """Index (into the flat list) of the smallest ``key`` per case, first on ties; -1 if none."""
    out = np.full(batch, -1)
    if cases.size == 0:
        return out
    order = np.lexsort((key, cases))
    groups, first = np.unique(cases[order], return_index=True)
    out[groups] = order[first]
    return out


def _rank_in_case(cases: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Rank (0 = smallest ``key``) of each candidate within its case."""
    order = np.lexsort((key, cases))
    sorted_cases = cases[order]
    start = np.searchsorted(sorted_cases, sorted_cases, side="left")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size) - start
    return rank


def _flat_rational(loop: LoopFrequency, cases: np.ndarray) -> Flat:
    """``x = log w`` (``(M,)``, case ``cases[i]``) -> ``R(e^x)`` (``(M,)``)."""
    sub = _subset(loop, cases)

    def value(x: np.ndarray) -> np.ndarray:
        return _rational(sub, np.exp(x)[:, None])[:, 0]

    return value


# --------------------------------------------------------------------------------------------
# margins


class Margins(NamedTuple):
    """Robustness figures per case, arrays ``(B,)`` (floats from :func:`case_margins`);
    ``inf`` where a crossing does not exist, and every figure ``inf`` for a case with a
    non-finite coefficient (never NaN).

    ``gain_margin`` linear (not dB) at ``phase_crossover`` (rad/s); ``phase_margin`` in degrees
    at ``gain_crossover`` (rad/s); ``delay_margin`` in seconds (the extra dead time that first
    brings a gain crossover onto -1: ``min_i max(PM_i, 0)/w_i`` over the gain crossovers
    ``w_i``; for a sampled loop the same continuous-time delay); ``ms = max |S|`` at
    ``ms_frequency`` (``1/ms`` is python-control's stability margin ``sm``); ``mt = max |T|``
    at ``mt_frequency``.
    """

    gain_margin: Any
    phase_margin: Any
    phase_crossover: Any
    gain_crossover: Any
    delay_margin: Any
    ms: Any
    ms_frequency: Any
    mt: Any
    mt_frequency: Any


def _margin_grid(
    loop: LoopFrequency, ts, points_per_decade: int, low: float, high: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(omega, valid, top)``: the lattice per case, with sampled cases cut at the Nyquist
    frequency ``top = pi/h`` (the first lattice point beyond it becomes ``pi/h``); ``top`` is
    ``inf`` for continuous cases."""
    omega = frequency_grid(np.broadcast_to(ts, (loop.batch,)), points_per_decade, low, high)
    h = loop.sample_time
    top = np.where(h > 0, np.pi / np.where(h > 0, h, 1.0), np.inf)[:, None]
    below = omega < top * (1.0 - 1e-12)
    first_beyond = np.cumsum(~below, axis=1) == 1
    valid = below | first_beyond
    omega = np.where(below, omega, np.minimum(omega, top))
    return omega, valid, top[:, 0]


def _static_gain(loop: LoopFrequency) -> np.ndarray:
    """``L`` at ``w = 0`` (real, ``(B,)``), ``inf`` where the loop has a pole there."""
    law = loop.law
    at = np.where(loop.sampled, 1.0, 0.0)  # s = 0 or z = 1
    poles = np.diagonal(law.a, axis1=-2, axis2=-1)
    residues = law.cc * law.by
    seen = residues != 0.0
    gap = at[:, None] - poles
    # the ZOH keeps the DC gain, so the continuous plant's serves both kinds of case
    den = loop.plant_den[:, -1]
    integrating = np.any(seen & (gap == 0.0), axis=1) | (den == 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(seen & (gap != 0.0), residues / np.where(gap != 0, gap, 1.0), 0.0)
        controller = -(law.dy + np.sum(terms, axis=1))
        plant = loop.plant_num[:, -1] / np.where(den != 0, den, 1.0)
    return np.where(integrating, np.inf, controller * plant)


def _grid_peaks(values: np.ndarray, keep: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Grid local maxima of ``values (B, K)`` (``-inf`` where unusable) worth refining: those
    within 10 % of the case's maximum, at most ``keep`` per case. Returns ``(cases, index)``."""
    local = np.ones(values.shape, dtype=bool)
    local[:, 1:] &= values[:, 1:] >= values[:, :-1]
    local[:, :-1] &= values[:, :-1] >= values[:, 1:]
    best = np.max(values, axis=1, keepdims=True)
    local &= np.isfinite(values) & (values >= 0.9 * best)
    cases, index = np.nonzero(local)
    if cases.size:
        first = _rank_in_case(cases, -values[cases, index]) < keep
        cases, index = cases[first], index[first]
    return cases, index


def _crossing_roots(func: Flat, x: np.ndarray, f: np.ndarray, cases, index) -> np.ndarray:
    """Refined roots of ``func`` in the lattice intervals ``(cases, index)`` of ``x`` where
    the grid values ``f`` bracket one; the Illinois start is the linear interpolation."""
    return _illinois(
        func, x[cases, index], x[cases, index + 1], f[cases, index], f[cases, index + 1]
    )


def _refine_grid(
    loop: LoopFrequency,
    omega: np.ndarray,
    valid: np.ndarray,
    rational: np.ndarray,
    levels: int = 4,
    pieces: int = 16,
    most: int = 32,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``R`` changes between two grid points by more than pi/4 in phase or 0.5 in
    ``log|R|`` (a lightly damped pole or zero pair), add ``pieces - 1`` points (geometric) in
    the interval; repeat up to ``levels`` times, at most ``most`` intervals per case and
    level. Returns the merged ``(omega, valid, R)``, each ``(B, K')``, sorted in ``omega``
    (padding at the end is marked invalid)."""
    for _ in range(levels):
        pair = valid[:, :-1] & valid[:, 1:]
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = rational[:, 1:] / rational[:, :-1]
            severity = np.maximum(
                np.abs(np.angle(ratio)) / (np.pi / 4), np.abs(np.log(np.abs(ratio))) / 0.5
            )
        coarse = pair & (severity > 1.0) & np.isfinite(severity)
        cases, index = np.nonzero(coarse)
        if cases.size == 0:
            break
        rank = _rank_in_case(cases, -severity[cases, index])
        cases, index, rank = cases[rank < most], index[rank < most], rank[rank < most]
        fractions = np.arange(1, pieces) / pieces
        w_a, w_b = omega[cases, index], omega[cases, index + 1]
        new_w = w_a[:, None] * (w_b / w_a)[:, None] ** fractions[None, :]  # (M, pieces - 1)
        new_r = _rational(_subset(loop, cases), new_w)
        width = (pieces - 1) * (int(rank.max()) + 1)
        extra_w = np.repeat(omega[:, -1:], width, axis=1)
        extra_r = np.zeros((loop.batch, width), dtype=complex)
        extra_valid = np.zeros((loop.batch, width), dtype=bool)
        slots = rank[:, None] * (pieces - 1) + np.arange(pieces - 1)[None, :]
        extra_w[cases[:, None], slots] = new_w
        extra_r[cases[:, None], slots] = new_r
        extra_valid[cases[:, None], slots] = True
        omega = np.concatenate([omega, extra_w], axis=1)
        order = np.argsort(omega, axis=1, kind="stable")
        omega = np.take_along_axis(omega, order, axis=1)
        rational = np.take_along_axis(np.concatenate([rational, extra_r], axis=1), order, axis=1)
        valid = np.take_along_axis(np.concatenate([valid, extra_valid], axis=1), order, axis=1)
        # padding sorts beside the last lattice point: keep it invalid and after the valid ones
    return omega, valid, rational


@_quiet
def margins(
    loop: LoopFrequency,
    ts,
    points_per_decade: int = POINTS_PER_DECADE,
    low: float = MARGIN_DECADES[0],
    high: float = MARGIN_DECADES[1],
) -> Margins:
    """Gain, phase and delay margins, Ms and Mt of every case (:class:`Margins`, ``(B,)``).

    ``ts`` (``(B,)`` or scalar, s) scales the lattice ``10^(j/P)/Ts`` over ``low .. high``
    decades (sampled cases stop at ``pi/h``).

    - Gain crossovers: sign changes of ``log|R|`` between lattice points, refined by the
      Illinois method on ``log|R(w)|`` over ``log w``. The phase margin at each is
      ``mod(arg L, 360 deg) - 180 deg``; the one of smallest ``|PM|`` is reported.
    - Phase crossovers (``L`` on the negative real axis): with the unwrapped phase
      ``phi(w) = arg R - w tau``, the levels ``(2n + 1) pi`` between two lattice points (with a
      fast delay, several per interval: the one where ``|R|`` is nearest 1 is kept), refined
      by the Illinois method on ``phi``; plus ``w = 0`` where ``L(0)`` is finite and negative.
      The gain margin ``1/|L|`` nearest 1 in ``|log|`` is reported, and for sampled loops a
      crossing at the Nyquist frequency itself is left out (both as
      ``control.stability_margins`` does).
    - Ms, Mt: the largest ``|S|``, ``|T|`` on the lattice, refined by golden-section search on
      ``[w_{k-1}, w_{k+1}]`` around the grid's largest local maxima and, with a delay, on half a
      turn of the delay around the phase crossovers where ``|R|`` is nearest 1 (where the peaks
      sit once the delay turns faster than the lattice). The peak is over the span: a loop
      whose ``|S|`` still grows at ``high`` (a biproper loop with a delay) reports its value
      there.
    """
    batch = loop.batch
    rows = np.arange(batch)
    omega, valid, top = _margin_grid(loop, ts, points_per_decade, low, high)
    rational = _rational(loop, omega)
    omega, valid, rational = _refine_grid(loop, omega, valid, rational)
    x = np.log(omega)
    ok = valid & np.isfinite(rational)
    pair = ok[:, :-1] & ok[:, 1:]
    with np.errstate(divide="ignore", invalid="ignore"):
        magnitude = np.abs(rational)
        log_mag = np.log(magnitude)
        step = np.angle(rational[:, 1:] / rational[:, :-1])
    step = np.where(pair & np.isfinite(step), step, 0.0)
    phase_r = np.empty_like(x)
    phase_r[:, 0] = 0.0
    np.cumsum(step, axis=1, out=phase_r[:, 1:])
    first_ok = np.argmax(ok, axis=1)
    anchor = np.angle(rational[rows, first_ok]) - phase_r[rows, first_ok]
    phase_r += np.where(np.isfinite(anchor), anchor, 0.0)[:, None]
    tau = loop.delay[:, None]
    delayed = bool(np.any(loop.delay > 0))
    phi = phase_r - omega * tau if delayed else phase_r
    value = rational * np.exp(-1j * omega * tau) if delayed else rational

    # gain crossovers
    positive = log_mag > 0
    finite_mag = np.isfinite(log_mag)
    crossing = pair & finite_mag[:, :-1] & finite_mag[:, 1:] & (positive[:, :-1] != positive[:, 1:])
    gc_cases, gc_index = np.nonzero(crossing)
    pm, wgc, dm = (np.full(batch, np.inf) for _ in range(3))
    if gc_cases.size:
        flat = _flat_rational(loop, gc_cases)
        with np.errstate(divide="ignore"):
            xs = _crossing_roots(
                lambda xx: np.log(np.abs(flat(xx))), x, log_mag, gc_cases, gc_index
            )
        w = np.exp(xs)
        at = flat(xs) * np.exp(-1j * w * loop.delay[gc_cases])
        margin = np.remainder(np.degrees(np.angle(at)), 360.0) - 180.0
        best = _best_per_case(gc_cases, np.abs(margin), batch)
        has = best >= 0
        pm = np.where(has, margin[np.maximum(best, 0)], np.inf)
        wgc = np.where(has, w[np.maximum(best, 0)], np.inf)
        np.minimum.at(dm, gc_cases, np.radians(np.maximum(margin, 0.0)) / w)

    # phase crossovers: the levels (2n + 1) pi in (min phi, max phi] of each interval
    quotient = np.floor((phi - np.pi) / (2.0 * np.pi))
    pc_cases, pc_index = np.nonzero(pair & (quotient[:, :-1] != quotient[:, 1:]))
    phi_a, phi_b = phi[pc_cases, pc_index], phi[pc_cases, pc_index + 1]
    lm_a, lm_b = log_mag[pc_cases, pc_index], log_mag[pc_cases, pc_index + 1]
    q_a, q_b = quotient[pc_cases, pc_index], quotient[pc_cases, pc_index + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        # the level nearest to where |R| = 1 (log|R| linear in the interval)
        to_one = np.clip(lm_a / (lm_a - lm_b), 0.0, 1.0)
        to_one = np.where(np.isfinite(to_one), to_one, 0.5)
        n = np.round((phi_a + to_one * (phi_b - phi_a) - np.pi) / (2.0 * np.pi))
        n = np.clip(n, np.minimum(q_a, q_b) + 1, np.maximum(q_a, q_b))
        level = (2.0 * n + 1.0) * np.pi
        fraction = np.clip((level - phi_a) / (phi_b - phi_a), 0.0, 1.0)
        log_at = lm_a + fraction * (lm_b - lm_a)
    score = np.abs(log_at)
    usable = np.isfinite(score)
    pc_cases, pc_index, level, fraction, log_at, score = (
        v[usable] for v in (pc_cases, pc_index, level, fraction, log_at, score)
    )
    cand_cases, cand_gm, cand_w = [], [], []
    if pc_cases.size:
        floor = np.full(batch, np.inf)
        np.minimum.at(floor, pc_cases, score)
        keep = (score <= floor[pc_cases] + 0.1) & (_rank_in_case(pc_cases, score) < 8)
        cases, index, target = pc_cases[keep], pc_index[keep], level[keep]
        flat = _flat_rational(loop, cases)
        base_value, base_phase = rational[cases, index], phase_r[cases, index]
        delay = loop.delay[cases]

        def phase_error(xx: np.ndarray) -> np.ndarray:
            return base_phase + np.angle(flat(xx) / base_value) - np.exp(xx) * delay - target

        xs = _illinois(
            phase_error,
            x[cases, index],
            x[cases, index + 1],
            phi[cases, index] - target,
            phi[cases, index + 1] - target,
        )
        w = np.exp(xs)
        with np.errstate(divide="ignore"):
            gains = 1.0 / np.abs(flat(xs))
        inside = w < top[cases] * (1.0 - 1e-9)
        cand_cases.append(cases[inside])
        cand_gm.append(gains[inside])
        cand_w.append(w[inside])
    static = _static_gain(loop)
    at_zero = np.nonzero(np.isfinite(static) & (static < 0.0))[0]
    cand_cases.append(at_zero)
    cand_gm.append(1.0 / np.abs(static[at_zero]))
    cand_w.append(np.zeros(at_zero.size))
    all_cases, all_gm, all_w = (np.concatenate(v) for v in (cand_cases, cand_gm, cand_w))
    gm, wpc = np.full(batch, np.inf), np.full(batch, np.inf)
    if all_cases.size:
        order = np.lexsort((all_w, all_cases))  # by frequency within a case: first on ties
        all_cases, all_gm, all_w = all_cases[order], all_gm[order], all_w[order]
        with np.errstate(divide="ignore"):
            best = _best_per_case(all_cases, np.abs(np.log(all_gm)), batch)
        has = best >= 0
        gm = np.where(has, all_gm[np.maximum(best, 0)], np.inf)
        wpc = np.where(has & np.isfinite(gm), all_w[np.maximum(best, 0)], np.inf)

    # Ms and Mt
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = np.abs(1.0 + value)
        grid_s = np.where(ok, 1.0 / distance, -np.inf)
        grid_t = np.where(ok, magnitude / distance, -np.inf)
    grid_s = np.where(np.isnan(grid_s), -np.inf, grid_s)
    grid_t = np.where(np.isnan(grid_t), -np.inf, grid_t)
    brackets = []
    for kind, grid in enumerate((grid_s, grid_t)):
        cases, index = _grid_peaks(grid)
        lo_index = np.where(ok[cases, np.maximum(index - 1, 0)], np.maximum(index - 1, 0), index)
        hi_end = np.minimum(index + 1, omega.shape[1] - 1)
        hi_index = np.where(ok[cases, hi_end], hi_end, index)
        brackets.append((kind, cases, x[cases, lo_index], x[cases, hi_index]))
        if delayed and pc_cases.size:
            brackets.append(
                (kind,)
                + _delay_brackets(kind, pc_cases, pc_index, fraction, log_at, x, tau[:, 0], grid)
            )
    kinds = np.concatenate([np.full(b[1].size, b[0]) for b in brackets])
    cases = np.concatenate([b[1] for b in brackets])
    lo = np.concatenate([b[2] for b in brackets])
    hi = np.minimum(np.concatenate([b[3] for b in brackets]), np.log(top[cases]))
    peaks = [np.max(grid_s, axis=1), np.max(grid_t, axis=1)]
    where = [omega[rows, np.argmax(grid_s, axis=1)], omega[rows, np.argmax(grid_t, axis=1)]]
    if cases.size:
        sub = _subset(loop, cases)
        is_t = kinds == 1

        def peak_value(xx: np.ndarray) -> np.ndarray:
            w = np.exp(xx)[:, None]
            v = (_rational(sub, w) * np.exp(-1j * w * sub.delay[:, None]))[:, 0]
            with np.errstate(divide="ignore", invalid="ignore"):
                result = np.where(is_t, np.abs(v), 1.0) / np.abs(1.0 + v)
            return np.where(np.isnan(result), -np.inf, result)

        xs, values = _golden_max(peak_value, lo, hi)
        for kind in (0, 1):
            mine = kinds == kind
            best = _best_per_case(cases[mine], -values[mine], batch)
            has = best >= 0
            pick = np.maximum(best, 0)
            better = has & (values[mine][pick] > peaks[kind])
            peaks[kind] = np.where(better, values[mine][pick], peaks[kind])
            where[kind] = np.where(better, np.exp(xs[mine][pick]), where[kind])
    # the limits at w -> 0 and (continuous loops) w -> inf, where the span does not reach
    for kind, (at_zero_value, at_inf_value) in enumerate(_peak_limits(loop, static)):
        for limit, frequency in ((at_zero_value, 0.0), (at_inf_value, np.inf)):
            wins = limit > peaks[kind]
            peaks[kind] = np.where(wins, limit, peaks[kind])
            where[kind] = np.where(wins, frequency, where[kind])
    result = Margins(
        gain_margin=gm,
        phase_margin=pm,
        phase_crossover=wpc,
        gain_crossover=wgc,
        delay_margin=dm,
        ms=peaks[0],
        ms_frequency=where[0],
        mt=peaks[1],
        mt_frequency=where[1],
    )
    usable = loop.finite
    return Margins(*(np.where(usable & ~np.isnan(v), v, np.inf) for v in result))


def _peak_limits(loop: LoopFrequency, static: np.ndarray):
    """``((|S(0)|, |S(inf)|), (|T(0)|, |T(inf)|))``, each ``(B,)``: the limits of ``|S|`` and
    ``|T|`` at ``w -> 0`` and ``w -> inf`` (``-inf`` for sampled cases, whose span ends at
    ``pi/h``). With a dead time and ``L(inf) = r e^{j theta} != 0`` the sup of the limit cycle,
    ``1/|1 - r|`` and ``r/|1 - r|``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        finite = np.isfinite(static)
        s_zero = np.where(finite, 1.0 / np.abs(1.0 + static), 0.0)
        t_zero = np.where(finite, np.abs(static) / np.abs(1.0 + static), 1.0)
        limit, proper = _loop_at_infinity(loop)
        r = np.abs(limit)
        turning = (loop.delay > 0) & (limit != 0)
        s_inf = np.where(turning, 1.0 / np.abs(1.0 - r), 1.0 / np.abs(1.0 + limit))
        t_inf = np.where(turning, r / np.abs(1.0 - r), r / np.abs(1.0 + limit))
    s_inf = np.where(proper, s_inf, 0.0)
    t_inf = np.where(proper, t_inf, 1.0)
    sampled = loop.sampled
    nan_free = [np.where(np.isnan(v), np.inf, v) for v in (s_zero, s_inf, t_zero, t_inf)]
    s_zero, s_inf, t_zero, t_inf = nan_free
    return (
        (s_zero, np.where(sampled, -np.inf, s_inf)),
        (t_zero, np.where(sampled, -np.inf, t_inf)),
    )


def _delay_brackets(kind, cases, index, fraction, log_at, x, tau, grid):
    """Golden-section brackets ``(cases, lo, hi)`` (log w) for the peaks of ``|S|`` (``kind``
    0) or ``|T|`` (1) near the phase crossovers ``(cases, index, fraction)`` of loops with a
    delay: where the delay turns faster than ``R`` changes, the peaks sit at the crossovers,
    ``|S| ~ 1/|1 - |R||``, ``|T| ~ |R|/|1 - |R||``. Kept: estimates within 2 % of the grid
    maximum or above it, at most 4 per case; each bracket spans half a turn of the delay."""
    r = np.exp(log_at)
    with np.errstate(divide="ignore"):
        estimate = (1.0 if kind == 0 else r) / np.abs(1.0 - r)
    keep = (tau[cases] > 0) & (estimate >= 0.98 * np.max(grid, axis=1)[cases])
    cases, index, fraction, estimate = (v[keep] for v in (cases, index, fraction, estimate))
    if cases.size:
        first = _rank_in_case(cases, -estimate) < 4
        cases, index, fraction = cases[first], index[first], fraction[first]
    xc = x[cases, index] + fraction * (x[cases, index + 1] - x[cases, index])
    wc = np.exp(xc)
    half_turn = np.pi / (2.0 * np.maximum(tau[cases], 1e-300))
    return cases, np.log(np.maximum(wc - half_turn, 0.5 * wc)), np.log(wc + half_turn)


# --------------------------------------------------------------------------------------------
# the Nyquist test


class NyquistResult(NamedTuple):
    """Closed-loop stability by the argument principle, arrays ``(B,)``.

    ``stable``: no closed-loop pole right of ``Re s = eps`` (False where not ``conclusive``);
    ``conclusive``: the test applies and its count is trustworthy; ``unstable_poles``: the
    number ``Z`` of closed-loop poles right of the line (-1 where not conclusive);
    ``open_loop_poles``: ``P``, the open-loop poles right of the line.
    """

    stable: np.ndarray
    conclusive: np.ndarray
    unstable_poles: np.ndarray
    open_loop_poles: np.ndarray


def _right_roots(den: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Number of roots with real part ``> eps`` of each padded polynomial ``den (B, P)``.

    Exact roots at 0 (trailing zero coefficients) are taken out first (they are never right of
    ``eps > 0``, and a multiple root at 0 would come back from ``eig`` spread by
    ``eps_mach^(1/k)``); the rest is brought to degree ``P - 1`` by factors ``(s + 1)``
    (stable, not counted) and solved as batched companion matrices.
    """
    batch, length = den.shape
    if length <= 1:
        return np.zeros(batch, dtype=int)
    nonzero = den != 0.0
    lead = np.argmax(nonzero, axis=1)
    trailing = np.argmax(nonzero[:, ::-1], axis=1)
    # shift right by the trailing zeros: q(s) = den(s) / s^trailing
    source = np.arange(length)[None, :] - trailing[:, None]
    q = np.where(source >= 0, np.take_along_axis(den, np.clip(source, 0, None), axis=1), 0.0)
    degree = length - 1 - lead - trailing
    lead_value = den[np.arange(batch), lead]
    q = q / np.where(lead_value != 0, lead_value, 1.0)[:, None]
    for r in range(length - 1):
        grow = degree + r < length - 1
        if not np.any(grow):
            break
        shifted = np.concatenate([q[:, 1:], np.zeros((batch, 1))], axis=1)  # q s
        q = np.where(grow[:, None], q + shifted, q)
    n = length - 1
    companion = np.zeros((batch, n, n))
    companion[:, 0, :] = -q[:, 1:]
    companion[:, np.arange(1, n), np.arange(n - 1)] = 1.0
    roots = np.linalg.eigvals(companion)
    return np.sum(roots.real > eps[:, None], axis=1)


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
def nyquist_stable(
    loop: LoopFrequency,
    ts,
    points_per_decade: int = POINTS_PER_DECADE,
    low: float = NYQUIST_DECADES[0],
    high: float = NYQUIST_DECADES[1],
    max_levels: int = 8,
) -> NyquistResult:
    """Closed-loop stability of continuous loops with the exact dead time (argument principle).

    As ``robustness.nyquist_stable``: on the line ``s = eps + j w`` (``eps = 1e-7/Ts``, which
    leaves the integrators' poles at 0 to its left), the number of closed-loop poles right of
    the line is ``Z = P - N``, with ``P`` the open-loop poles right of it (the plant's, from its
    denominator, and the controller's modes that it excites and sees) and ``N`` the
    counter-clockwise turns of ``1 + L`` as ``w`` runs from ``-inf`` to ``inf``: twice the turn
    over ``w >= 0`` (``L(eps - jw)`` is the conjugate), closed at ``w = inf`` by the limit
    ``1 + L(inf)``. The turn over the lattice ``[0, 10^(j/P)/Ts ...]`` (``low .. high`` decades)
    is summed from the principal angle steps of ``1 + L``; a step is trusted where ``R``
    changes by under pi/8 in phase and 0.25 in log-magnitude, and either ``|L| < 0.5`` at both
    ends (``1 + L`` stays in the disc ``|v - 1| < 0.5``) or the delay turns by under pi/8 and
    ``1 + L`` by under pi/8 in phase and 0.25 in log-magnitude. Other steps are cut into
    finer steps (up to ``max_levels`` times, each at most 1024-fold) until they are trusted.

    Not conclusive (``conclusive = False``, ``stable = False``) where:

    - a coefficient (gain, plant) is not finite;
    - the case is sampled (its loop is finite-dimensional: use the closed-loop eigenvalues);
    - ``|L - L(inf)|`` is not below ``0.5 |1 + L(inf)|`` over the span's last decade (``|L|``
      decays too slowly), or the loop has a dead time and does not vanish at ``w = inf``
      (``L(inf) != 0``: a neutral loop, infinitely many poles near the axis), or is improper
      (ideal PID on a biproper plant);
    - ``1 + L`` comes within 1e-6 of 0 on the contour (a closed-loop pole within about
      ``1e-6/|L'|`` of the line, e.g. on the imaginary axis: marginal), a step cannot be
      resolved, a value is not finite, or the total turn is not a whole number of turns
      within 0.1.

    Returns a :class:`NyquistResult` of ``(B,)`` arrays.
    """
    batch = loop.batch
    ts = np.broadcast_to(np.asarray(ts, dtype=np.float64), (batch,))
    eps = 1e-7 / ts
    limit, proper = _loop_at_infinity(loop)
    eligible = ~loop.sampled & loop.finite & proper & ((loop.delay == 0.0) | (limit == 0.0))
    open_loop = _right_roots(loop.plant_den, eps) + _controller_right_poles(loop, eps)
    zeros = np.full(batch, -1)
    conclusive = np.zeros(batch, dtype=bool)
    members = np.nonzero(eligible)[0]
    if members.size:
        sub = _subset(loop, members)
        count, decided = _winding(
            sub, eps[members], ts[members], limit[members], points_per_decade, low, high, max_levels
        )
        found = open_loop[members] - count
        decided &= found >= 0
        zeros[members] = np.where(decided, found, -1)
        conclusive[members] = decided
    return NyquistResult(
        stable=conclusive & (zeros == 0),
        conclusive=conclusive,
        unstable_poles=zeros,
        open_loop_poles=open_loop,
    )


def _winding(
    loop: LoopFrequency,
    eps: np.ndarray,
    ts: np.ndarray,
    limit: np.ndarray,
    points_per_decade: int,
    low: float,
    high: float,
    max_levels: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``(N, decided)``: the counter-clockwise turns of ``1 + L`` along ``Re s = eps`` (the
    whole line, closed at infinity by ``1 + L(inf)``), and whether the count is trustworthy
    (see :func:`nyquist_stable`)."""
    batch = loop.batch
    lattice = frequency_grid(ts, points_per_decade, low, high)
    omega = np.concatenate([np.zeros((batch, 1)), lattice], axis=1)
    tau = loop.delay

    def evaluate(sub: LoopFrequency, sub_eps: np.ndarray, w: np.ndarray):
        s = sub_eps[:, None] + 1j * w
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            feedback, _ = frequency_response(sub.law, s)
            r = feedback * _horner(sub.num, s) / _horner(sub.den, s)
            return r, r * np.exp(-s * sub.delay[:, None])

    rational, value = evaluate(loop, eps, omega)
    finite = np.all(np.isfinite(value), axis=1)
    closest = np.min(np.abs(1.0 + value), axis=1)  # how near 1 + L comes to 0
    # the tail: over the last decade L must already be near its limit
    tail = value[:, -(points_per_decade + 1) :]
    near = np.abs(tail - limit[:, None]) < 0.5 * np.abs(1.0 + limit)[:, None]
    decided = finite & np.all(near, axis=1)

    total = np.zeros(batch)
    cases = np.repeat(np.arange(batch), omega.shape[1] - 1)
    w_a, w_b = omega[:, :-1].ravel(), omega[:, 1:].ravel()
    r_a, r_b = rational[:, :-1].ravel(), rational[:, 1:].ravel()
    l_a, l_b = value[:, :-1].ravel(), value[:, 1:].ravel()
    keep = decided[cases]
    cases, w_a, w_b, r_a, r_b, l_a, l_b = (v[keep] for v in (cases, w_a, w_b, r_a, r_b, l_a, l_b))
    for level in range(max_levels + 1):
        trusted, increment, pieces = _check(w_a, w_b, r_a, r_b, l_a, l_b, tau[cases])
        np.add.at(total, cases[trusted], increment[trusted])
        bad = ~trusted
        if not np.any(bad):
            break
        if level == max_levels or pieces[bad].sum() > 4_000_000:
            decided[cases[bad]] = False  # not resolved (or too costly to resolve)
            break
        cases, w_a, w_b, pieces = cases[bad], w_a[bad], w_b[bad], pieces[bad]
        owner = np.repeat(np.arange(cases.size), pieces + 1)
        start = np.repeat(np.cumsum(pieces + 1) - (pieces + 1), pieces + 1)
        j = np.arange(owner.size) - start
        w = w_a[owner] + (w_b[owner] - w_a[owner]) * (j / pieces[owner])
        end = j == pieces[owner]
        w[end] = w_b[owner][end]
        r, v = evaluate(_subset(loop, cases[owner]), eps[cases[owner]], w[:, None])
        r, v = r[:, 0], v[:, 0]
        np.minimum.at(closest, cases[owner], np.abs(1.0 + v))
        nxt = np.nonzero(~end)[0]
        cases = cases[owner[nxt]]
        w_a, w_b, r_a, r_b, l_a, l_b = w[nxt], w[nxt + 1], r[nxt], r[nxt + 1], v[nxt], v[nxt + 1]

    # close at w = inf; 1 + L is real at both ends, so the turn over w >= 0 is k pi, and the
    # turn over w <= 0 (the conjugate path) is the same
    with np.errstate(invalid="ignore", divide="ignore"):
        closing = np.angle((1.0 + limit) / (1.0 + value[:, -1]))
    turns = (total + closing) / np.pi
    count = np.round(turns)
    # a closed-loop pole within ~1e-6/Ts of the line: marginal, not counted either way
    decided &= np.isfinite(turns) & (np.abs(turns - count) < 0.1) & (closest > _MARGINAL)
    return np.where(decided, count, 0).astype(int), decided


def _controller_right_poles(loop: LoopFrequency, eps: np.ndarray) -> np.ndarray:
    """The controller's modes right of ``Re s = eps`` that ``y`` excites and ``u`` sees."""
    poles = np.diagonal(loop.law.a, axis1=-2, axis2=-1)
    seen = np.asarray(loop.law.cc * loop.law.by) != 0.0
    return np.sum(seen & (poles > eps[:, None]), axis=1)


def _check(w_a, w_b, r_a, r_b, l_a, l_b, tau):
    """Per step ``[w_a, w_b]`` with ``R`` and ``L`` at its ends: ``(trusted, increment,
    pieces)``, the principal angle step of ``1 + L`` and, where not trusted, into how many
    pieces to cut it."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r_ratio = r_b / r_a
        v_ratio = (1.0 + l_b) / (1.0 + l_a)
        r_turn = np.abs(np.angle(r_ratio))
        r_size = np.abs(np.log(np.abs(r_ratio)))
        v_turn = np.abs(np.angle(v_ratio))
        v_size = np.abs(np.log(np.abs(v_ratio)))
    rotation = tau * (w_b - w_a)
    small = np.maximum(np.abs(l_a), np.abs(l_b)) < 0.5
    limit = np.pi / 8
    r_fine = (r_turn <= limit) & (r_size <= 0.25)
    r_fine = r_fine | ((r_a == 0) & (r_b == 0))
    v_fine = (rotation <= limit) & (v_turn <= limit) & (v_size <= 0.25)
    finite = np.isfinite(v_ratio) & np.isfinite(l_a) & np.isfinite(l_b)
    trusted = finite & r_fine & (small | v_fine)
    worst = np.maximum.reduce(
        [
            np.where(np.isfinite(r_turn), r_turn, np.pi),
            np.where(np.isfinite(r_size), r_size * np.pi / 2, np.pi),
            np.where(small, 0.0, rotation),
            np.where(small | ~np.isfinite(v_turn), 0.0, v_turn),
            np.where(small | ~np.isfinite(v_size), 0.0, v_size * np.pi / 2),
        ]
    )
    pieces = np.clip(np.ceil(worst / (np.pi / 32)), 2, 1024).astype(int)
    return trusted, np.where(finite, np.angle(v_ratio), 0.0), pieces


# --------------------------------------------------------------------------------------------
# conveniences for validated cases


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


def margins_of_cases(cases: Sequence[Any], gains) -> Margins:
    """:func:`margins` of ``B`` cases (see :func:`loop_of_cases`) on their own ``ts``."""
    ts = np.array([case.ts for case in cases], dtype=np.float64)
    return margins(loop_of_cases(cases, gains), ts)


def nyquist_of_cases(cases: Sequence[Any], gains) -> NyquistResult:
    """:func:`nyquist_stable` of ``B`` cases (see :func:`loop_of_cases`)."""
    ts = np.array([case.ts for case in cases], dtype=np.float64)
    return nyquist_stable(loop_of_cases(cases, gains), ts)


def case_margins(case: Any, gains) -> Margins:
    """:func:`margins` of one case, as a :class:`Margins` of Python floats."""
    result = margins_of_cases([case], np.asarray(gains, dtype=np.float64)[None, :])
    return Margins(*(float(v[0]) for v in result))


def case_nyquist_stable(case: Any, gains) -> bool | None:
    """The Nyquist decision of one case: True or False, ``None`` where not conclusive."""
    result = nyquist_of_cases([case], np.asarray(gains, dtype=np.float64)[None, :])
    return bool(result.stable[0]) if result.conclusive[0] else None
