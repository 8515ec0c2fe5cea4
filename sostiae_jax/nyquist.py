"""Closed-loop stability with the exact dead time, by the argument principle, batched.

Counts the zeros of ``1 + L(s)`` right of ``Re s = eps`` from the winding of ``1 + L`` along
that line, on the Nyquist span of the grid of :mod:`sostiae_jax.frequency` (see its docstring),
and the open-loop poles right of it. A sampled loop's stability is decided on its discrete
loop's eigenvalues instead (:mod:`sostiae_jax.stability`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from .controller import frequency_response
from .frequency import (
    _MARGINAL,
    NYQUIST_DECADES,
    POINTS_PER_DECADE,
    LoopFrequency,
    _horner,
    _loop_at_infinity,
    _subset,
    frequency_grid,
    loop_of_cases,
)

__all__ = ["NyquistResult", "nyquist_stable", "nyquist_of_cases", "case_nyquist_stable"]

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


def nyquist_of_cases(cases: Sequence[Any], gains) -> NyquistResult:
    """:func:`nyquist_stable` of ``B`` cases (see :func:`loop_of_cases`)."""
    ts = np.array([case.ts for case in cases], dtype=np.float64)
    return nyquist_stable(loop_of_cases(cases, gains), ts)


def case_nyquist_stable(case: Any, gains) -> bool | None:
    """The Nyquist decision of one case: True or False, ``None`` where not conclusive."""
    result = nyquist_of_cases([case], np.asarray(gains, dtype=np.float64)[None, :])
    return bool(result.stable[0]) if result.conclusive[0] else None
