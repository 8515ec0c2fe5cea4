"""Gain and phase margins, delay margin, Ms and Mt of a batch of loops, exact to the grid.

The grid of :mod:`sostiae_jax.frequency` only brackets: crossings are interpolated linearly in
``log w``, then refined by the Illinois (regula falsi) method on the exact function, and the
peaks of ``|S|`` and ``|T|`` by golden-section steps on the exact function around the grid
maxima; a pure delay is handled exactly at any frequency (see the module docstring of
:mod:`sostiae_jax.frequency` for the accuracy measured).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from .frequency import (
    _GOLDEN_STEPS,
    _ROOT_STEPS,
    MARGIN_DECADES,
    POINTS_PER_DECADE,
    LoopFrequency,
    _loop_at_infinity,
    _quiet,
    _rational,
    _subset,
    frequency_grid,
    loop_of_cases,
)

__all__ = ["Margins", "margins", "margins_of_cases", "case_margins"]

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
        rational = np.concatenate([rational, extra_r], axis=1)
        valid = np.concatenate([valid, extra_valid], axis=1)
        # only the rows given new points need sorting (the others' padding, their last point
        # repeated, already sorts last): 11 of the 264-case grid's 288, its margins 69 -> 58-62
        # ms (min of 21, benchmarks/report_timing.py --stage margins), the same bits; padding
        # sorts beside the last lattice point: kept invalid, after the valid points
        rows = np.unique(cases)
        block = omega[rows]
        order = np.argsort(block, axis=1, kind="stable")
        omega[rows] = np.take_along_axis(block, order, axis=1)
        rational[rows] = np.take_along_axis(rational[rows], order, axis=1)
        valid[rows] = np.take_along_axis(valid[rows], order, axis=1)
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


def margins_of_cases(cases: Sequence[Any], gains) -> Margins:
    """:func:`margins` of ``B`` cases (see :func:`loop_of_cases`) on their own ``ts``."""
    ts = np.array([case.ts for case in cases], dtype=np.float64)
    return margins(loop_of_cases(cases, gains), ts)


def case_margins(case: Any, gains) -> Margins:
    """:func:`margins` of one case, as a :class:`Margins` of Python floats."""
    result = margins_of_cases([case], np.asarray(gains, dtype=np.float64)[None, :])
    return Margins(*(float(v[0]) for v in result))
