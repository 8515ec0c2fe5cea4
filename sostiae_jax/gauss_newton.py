"""A batched projected Gauss-Newton method for sums of weighted L1 and L2 residuals.

The objective of one lane is ``f = sum_i w_i |r_i|^p_i`` (``p_i`` 1 or 2, see
:mod:`sostiae_jax.objective`); around the current point ``r(d) = r + J d``. A step minimises that
linearised objective by iteratively reweighted least squares: with ``Omega_i = w_i / |r_i(d)|``
for L1 rows and ``2 w_i`` for L2 rows, the model's gradient is ``J' Omega r(d)`` and its
(majorising) Hessian ``J' Omega J``, and a few Newton solves of that model converge to the
minimiser of the linearised problem (for L1 rows this is IRLS, for L2 rows Gauss-Newton).

A *problem* may have several member lanes (robust tuning, :mod:`sostiae_jax.robust`): one set of
gains, every member's loop. ``aggregate = mean`` minimises ``sum_m w_m f_m`` (the members' models
add up); ``aggregate = max`` minimises ``max_m f_m``, which is nonsmooth where members tie. Each
reweighting majorises every member's linearised objective by its IRLS quadratic ``q_m`` (``q_m >=
phi_m``, equal at the current step) and minimises ``max_m q_m`` (so the model's maximum never
rises): Newton steps with a backtracking line search on the smooth maximum ``tau log sum_m
exp(q_m/tau)``, whose curvature has the cross-member term ``(sum lambda g g' - g_bar g_bar') / tau``
that makes ties solvable, with ``tau`` shrinking from 1e-2 to 1e-4 of the objective.

For problems of one lane each (the default path) the step is computed inside the jitted call
that simulates the points (:func:`linearise_step`), so no residuals go back to the host between
iterations. In the polish (``newton=True``) it is a Newton step rather than IRLS: the IRLS
majoriser ``J' Omega J`` is
about ``log n`` times the linearised objective's curvature along the directions that move a sign
change of the residual, so IRLS steps fall short and the outer iterations converge linearly
(the polish ran into its 60-iteration cap on the 264-case grid). The trapezoid sum of ``|r|`` is
piecewise linear in the step and has no curvature to use; the integral of ``|r|`` over straight
lines between the samples (:func:`segment_model`) has, ``2 h q q' / |u - v|^3`` on each segment
where ``r`` changes sign, and is smooth. Each of the ``inner`` passes takes the Newton direction
of that interpolated model (plus :data:`MAJORISER_SHARE` of the majoriser, for directions that
move no sign change), picks the best of :data:`MODEL_ALPHAS` along it on the trapezoid model
itself, and keeps the IRLS step instead where that is lower: the linearised objective never
rises. L2 rows enter with their exact curvature (Gauss-Newton). The refinement from the
screened starts keeps the IRLS step: its shorter steps stay in the basin they start in (with
Newton steps a load-weighted case on 1/(s+1)^3 left its basin for one at the gain cap, 4 %
higher). Robust problems take the host step (IRLS, above).

:func:`projected_gauss_newton` iterates with backtracking, per problem, and never lets the
objective rise. On the paper's plants it reaches the optimum in about 30 iterations where
projected Adam needed hundreds and BFGS stalls at the L1 objective's kinks
(``benchmarks/README.md``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._setup import jit
from .objective import (
    TIME_BLOCKS,
    KernelSpec,
    Linearisation,
    block_names,
    linearisation,
    linearisation_values,
    primal_objective,
)

__all__ = [
    "Members",
    "aggregate",
    "gauss_newton_step",
    "linearise_step",
    "model_chain",
    "segment_model",
    "projected_gauss_newton",
]

#: Floor on ``|r|`` in the reweighting of L1 rows (response units).
IRLS_FLOOR = 1e-9
#: Reweighted solves per step (the same on the host and in :func:`linearise_step`; 12 in the
#: jitted step lowered the outer iterations 25 -> 13 but cost more than they saved here,
#: ``benchmarks/README.md``).
INNER_ITERATIONS = 4
#: Levenberg damping (relative to the diagonal) of those solves.
DAMPING = 1e-6
#: The smooth maximum's temperature, relative to the objective: from TAU_START to TAU_END in
#: TAU_STEPS stages of NEWTON_STEPS line-searched Newton steps.
TAU_START = 1e-2
TAU_END = 1e-4
TAU_STEPS = 5
NEWTON_STEPS = 3
_ALPHAS = 0.5 ** np.arange(12)
#: The Newton model of :func:`linearise_step` adds this share of the IRLS majoriser to the
#: interpolated curvature, so that a direction that moves no sign change is still determined
#: (3e-3: 1e-3 to 1e-2 gave the same objectives on the 264-case grid, ``benchmarks/README.md``).
MAJORISER_SHARE = 3e-3
#: Step lengths tried along the Newton direction on the linearised model (0: stay).
MODEL_ALPHAS = (0.0,) + tuple(2.0**-k for k in range(-2, 8))
_PAIRS = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


class Members(NamedTuple):
    """Which lanes make up each problem: ``lanes (P, M)`` indices into the lane axis (padding
    slots point anywhere and have weight 0), ``weights (P, M)`` (mean: summing to 1), and
    ``maximum (P,)``: True where the problem's objective is the members' maximum."""

    lanes: np.ndarray
    weights: np.ndarray
    maximum: np.ndarray


def aggregate(values: np.ndarray, members: Members | None) -> np.ndarray:
    """Per-problem objective ``(P,)`` from per-lane values ``(K,)``: the weighted mean of the
    members, or their maximum."""
    if members is None:
        return values
    gathered = values[members.lanes]
    valid = members.weights > 0
    mean = np.sum(np.where(valid, gathered, 0.0) * members.weights, axis=1)
    worst = np.max(np.where(valid, gathered, -np.inf), axis=1)
    return np.where(members.maximum, worst, mean)


def _gradient(lin_g: np.ndarray, f: np.ndarray, members: Members | None) -> np.ndarray:
    if members is None:
        return lin_g
    gathered = lin_g[members.lanes]  # (P, M, 3)
    weights = members.weights[..., None]
    mean = np.sum(np.where(weights > 0, gathered, 0.0) * weights, axis=1)
    values = np.where(members.weights > 0, f[members.lanes], -np.inf)
    worst = np.take_along_axis(gathered, np.argmax(values, axis=1)[:, None, None], axis=1)[:, 0]
    return np.where(members.maximum[:, None], worst, mean)


def _lane_model(e, jac, weights, quadratic, d_lane):
    """Per lane at the step ``d_lane (K, 3)``: Hessian ``(K, 3, 3)``, gradient ``(K, 3)`` and
    value ``(K,)`` of the linearised objective (IRLS weights from ``r(d)``)."""
    count = d_lane.shape[0]
    d_model = d_lane.astype(e.dtype)
    r = e + (jac[0] * d_model[:, 0] + jac[1] * d_model[:, 1] + jac[2] * d_model[:, 2])
    magnitude = np.abs(r)
    floor = e.dtype.type(IRLS_FLOOR)
    if quadratic is None:
        omega = weights / np.maximum(magnitude, floor)
        value = np.einsum("nk,nk->k", weights, magnitude)
    else:
        omega = np.where(quadratic, 2.0 * weights, weights / np.maximum(magnitude, floor))
        value = np.einsum(
            "nk,nk->k", weights, np.where(quadratic, magnitude * magnitude, magnitude)
        )
    weighted = jac * omega
    hessian = np.empty((count, 3, 3))
    for i, j in _PAIRS:
        hessian[:, i, j] = hessian[:, j, i] = np.einsum("nk,nk->k", weighted[i], jac[j])
    gradient = np.einsum("ink,nk->ki", weighted, r).astype(np.float64)
    return hessian, gradient, value.astype(np.float64)


def _solve(hessian, gradient, free, xp=np):
    """The damped Newton step ``-H^-1 g`` per lane with held gains ``free = 0`` (``xp``:
    NumPy on the host, ``jax.numpy`` in :func:`linearise_step`).

    The system is symmetric positive definite (a sum of ``w J' J``-like terms, damped, the held
    gains' rows and columns replaced by the identity), so it is solved in closed form by
    symmetric Gaussian elimination without pivoting (``L D L'``), which is stable for such a
    system. ``jnp.linalg.solve`` would compile to LAPACK's ``getrf`` and ``trsm`` with a
    permutation loop per lane, and jaxlib's LAPACK kernels import ``scipy.linalg`` (0.12-0.19
    s of a process) at the first program that uses them.
    """
    eye = xp.eye(3)
    diag = xp.einsum("...ii->...i", hessian)
    scale = xp.maximum(diag, 1e-12 * diag.max(axis=-1, keepdims=True) + 1e-300)
    system = hessian + DAMPING * scale[..., :, None] * eye
    system = free[..., :, None] * system * free[..., None, :] + (1 - free)[..., :, None] * eye
    system = xp.where(xp.isfinite(system), system, 0.0) + 1e-300 * eye
    rhs = free * xp.where(xp.isfinite(gradient), gradient, 0.0)
    a00, a01, a02 = system[..., 0, 0], system[..., 0, 1], system[..., 0, 2]
    a11, a12, a22 = system[..., 1, 1], system[..., 1, 2], system[..., 2, 2]
    l10, l20 = a01 / a00, a02 / a00
    s11 = a11 - l10 * a01
    s12 = a12 - l10 * a02
    l21 = s12 / s11
    s22 = a22 - l20 * a02 - l21 * s12
    y0 = rhs[..., 0]
    y1 = rhs[..., 1] - l10 * y0
    y2 = rhs[..., 2] - l20 * y0 - l21 * y1
    x2 = y2 / s22
    x1 = (y1 - s12 * x2) / s11
    x0 = (y0 - a01 * x1 - a02 * x2) / a00
    return -xp.stack([x0, x1, x2], axis=-1)


#: :func:`_solve` in ``jax.numpy``. The device steps' small helpers are jitted with
#: ``inline=True``: a program's calls of one shape share one trace (a cold process traces less),
#: and their equations are inlined, so the program is the one written out.
_solve_device = jax.jit(partial(_solve, xp=jnp), inline=True)


def _smooth_max(q, tau):
    top = np.max(q, axis=-1, keepdims=True)
    return top[..., 0] + tau * np.log(np.sum(np.exp((q - top) / tau[..., None]), axis=-1))


def _minimax_of_quadratics(value, gradient, hessian, valid, free):
    """The step ``delta (P, 3)`` that minimises ``max_m q_m(delta)``, ``q_m = value_m + g_m . d
    + d' H_m d / 2`` over the members ``valid (P, M)`` (see the module docstring)."""
    problems = value.shape[0]
    delta = np.zeros((problems, 3))
    scale = np.maximum(np.max(np.where(valid, np.abs(value), 0.0), axis=1), 1e-300)
    floor = np.where(valid, 0.0, -np.inf)

    def quadratics(d):
        hd = np.einsum("pmij,pj->pmi", hessian, d)
        q = value + np.einsum("pmi,pi->pm", gradient, d) + 0.5 * np.einsum("pmi,pi->pm", hd, d)
        return q + floor, gradient + hd

    for tau_rel in np.geomspace(TAU_START, TAU_END, TAU_STEPS):
        tau = tau_rel * scale
        for _ in range(NEWTON_STEPS):
            q, dq = quadratics(delta)
            lam = np.exp((q - np.max(q, axis=1, keepdims=True)) / tau[:, None])
            lam = lam / np.sum(lam, axis=1, keepdims=True)
            g_bar = np.einsum("pm,pmi->pi", lam, dq)
            spread = np.einsum("pm,pmi,pmj->pij", lam, dq, dq) - np.einsum(
                "pi,pj->pij", g_bar, g_bar
            )
            curvature = np.einsum("pm,pmij->pij", lam, hessian) + spread / tau[:, None, None]
            step = _solve(curvature, g_bar, free)
            current = _smooth_max(q, tau)
            slope = np.einsum("pi,pi->p", g_bar, step)
            accepted = np.zeros(problems, dtype=bool)
            best = delta.copy()
            for alpha in _ALPHAS:  # Armijo backtracking, per problem
                trial = delta + alpha * step
                ok = ~accepted & (
                    _smooth_max(quadratics(trial)[0], tau) <= current + 1e-4 * alpha * slope
                )
                best = np.where(ok[:, None], trial, best)
                accepted |= ok
            delta = best
    return delta


Model = tuple[Linearisation, np.ndarray, "np.ndarray | None"]


def gauss_newton_step(
    models: Sequence[Model],
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    members: Members | None = None,
    inner: int = INNER_ITERATIONS,
) -> np.ndarray:
    """A step ``d (P, 3)`` that minimises the linearised (aggregate) objective.

    ``models`` holds, per group of lanes, ``(lin, weights, quadratic)``: the linearisation of
    its ``K_g`` lanes (flattened) and the model rows' weights and L2 flags ``(n_g, K_g)``
    (``quadratic=None``: every row L1, the paper's objective). Lanes are numbered group after
    group. ``theta``, ``lower``, ``upper`` are ``(P, 3)`` per problem and ``members`` maps
    problems to lanes (``None``: one group, lane ``k`` is problem ``k``). A gain on a bound
    whose descent direction points out of the box is held.
    """
    arrays = []
    for lin, weights, quadratic in models:
        count = np.asarray(lin.f).size
        e = np.asarray(lin.r).reshape(-1, count)
        arrays.append((e, np.asarray(lin.jac).reshape(3, -1, count), weights, quadratic))
    f_lanes = np.concatenate([np.asarray(lin.f).reshape(-1) for lin, _, _ in models])
    g_lanes = np.concatenate([np.asarray(lin.g).reshape(-1, 3) for lin, _, _ in models])
    g = _gradient(g_lanes, f_lanes, members)
    pinned = (lower >= upper) | ((theta <= lower) & (g > 0)) | ((theta >= upper) & (g < 0))
    free = (~pinned).astype(np.float64)
    robust_max = members is not None and bool(np.any(members.maximum))
    steps = inner
    d = np.zeros_like(theta)
    owner = np.arange(f_lanes.size)
    if members is not None:
        owner = np.zeros(f_lanes.size, dtype=int)
        valid = members.weights > 0
        owner[members.lanes[valid]] = np.nonzero(valid)[0]
    with np.errstate(all="ignore"):
        for _ in range(steps):
            d_lane = d[owner]
            parts, start = [], 0
            for e, jac, weights, quadratic in arrays:
                count = e.shape[1]
                parts.append(_lane_model(e, jac, weights, quadratic, d_lane[start : start + count]))
                start += count
            hessian, gradient, value = (np.concatenate(p) for p in zip(*parts, strict=True))
            if members is None:
                d = d + _solve(hessian, gradient, free)
                continue
            w = members.weights[..., None]
            h_m, g_m = hessian[members.lanes], gradient[members.lanes]
            step = _solve(np.sum(w[..., None] * h_m, axis=1), np.sum(w * g_m, axis=1), free)
            if robust_max:
                worst = _minimax_of_quadratics(
                    value[members.lanes], g_m, h_m, members.weights > 0, free
                )
                step = np.where(members.maximum[:, None], worst, step)
            d = d + step
    return np.where(np.isfinite(d), d, -g)


def segment_model(r, jac, weights, chain):
    """The integral of ``|r|`` over the straight line between consecutive rows, on the segments
    where ``r`` changes sign: the curvature the trapezoid sum of ``|r|`` lacks.

    ``r (K, n)`` residuals and ``jac (3, K, n)`` their derivatives along the rows (time samples,
    lane-major), ``weights (K, n)`` the rows' (trapezoid) weights and ``chain (K, n-1)`` whether
    rows ``i`` and ``i+1`` are consecutive samples of one L1 block. On a segment with ``u = r_i``
    and ``v = r_{i+1}`` of opposite signs and weight ``h`` (the mean of the two rows'), the
    integral is ``phi = h (u^2 + v^2) / (2 |u - v|)``, smooth in ``d`` (the trapezoid sum gives
    ``h (|u| + |v|) / 2``, piecewise linear). Returns ``(hessian (6, K), correction (K, n))``:
    the six distinct entries of ``sum phi''`` (in :data:`_PAIRS` order; ``phi'' = 2 h q q' /
    |u - v|^3`` with ``q = v J_i - u J_{i+1}``) and per row the coefficient that turns the
    trapezoid gradient ``sum w sign(r) J`` into that of the interpolated sum.
    """
    u, v = r[:, :-1], r[:, 1:]
    cross = chain & (u * v < 0)
    gap = jnp.where(cross, jnp.abs(u - v), 1.0)
    h = 0.5 * (weights[:, :-1] + weights[:, 1:])
    direction = jnp.sign(u - v)
    scale = jnp.where(cross, 0.5 * h / (gap * gap), 0.0)
    trapezoid = jnp.where(cross, 0.5 * h, 0.0)  # the trapezoid's h/2 per end, taken out
    du = scale * direction * (u * u - 2.0 * u * v - v * v) - trapezoid * jnp.sign(u)
    dv = scale * direction * (u * u + 2.0 * u * v - v * v) - trapezoid * jnp.sign(v)
    zero = jnp.zeros_like(r[:, :1])
    correction = jnp.concatenate([du, zero], 1) + jnp.concatenate([zero, dv], 1)
    curvature = jnp.where(cross, 2.0 * h / (gap * gap * gap), 0.0)
    q = [v * jac[k][:, :-1] - u * jac[k][:, 1:] for k in range(3)]
    hessian = jnp.stack([jnp.sum(curvature * q[i] * q[j], -1) for i, j in _PAIRS])
    return hessian, correction


@partial(jax.jit, inline=True)
def _assemble(pairs):
    """``(..., 3, 3)`` from the six distinct entries ``(6, ...)`` in :data:`_PAIRS` order."""
    rows = [
        jnp.stack([pairs[_PAIRS.index((min(i, j), max(i, j)))] for j in range(3)], -1)
        for i in range(3)
    ]
    return jnp.stack(rows, -2)


def _device_step(
    lin: Linearisation, weights, quadratic, theta, lower, upper, inner: int, chain=None
):
    """The step of one group of single-lane problems, in ``jax.numpy`` (see the module
    docstring): ``theta``, ``lower``, ``upper`` ``(K, 3)`` with ``K`` the flattened lanes of
    ``lin``. With ``chain`` ``(n-1,)`` (static: whether model rows ``i`` and ``i+1`` are
    consecutive samples of one time block) the Newton step on the interpolated model, else the
    IRLS step of :func:`gauss_newton_step`."""
    count = theta.shape[0]
    # lane-major (K, n) rows, materialised once: XLA would otherwise recompute the residuals
    # (a gather from the responses) inside every solve
    e, jac = jax.lax.optimization_barrier(
        (lin.r.reshape(-1, count).T, jnp.swapaxes(lin.jac.reshape(3, -1, count), 1, 2))
    )
    weights = weights.T
    quadratic = None if quadratic is None else quadratic.T
    g = lin.g.reshape(count, 3)
    pinned = (lower >= upper) | ((theta <= lower) & (g > 0)) | ((theta >= upper) & (g < 0))
    free = (~pinned).astype(theta.dtype)
    floor = jnp.asarray(IRLS_FLOOR, e.dtype)
    if chain is not None:
        l1 = weights > 0 if quadratic is None else (weights > 0) & ~quadratic
        links = jnp.asarray(chain)[None] & l1[:, :-1] & l1[:, 1:]
        alphas = jnp.asarray(MODEL_ALPHAS, e.dtype)

    if chain is None:  # IRLS, tile by tile (see IRLS_TILE)
        parts = (e, jac[0], jac[1], jac[2], weights, quadratic, free)
        tiled = _lane_tiles(parts, IRLS_TILE)
        d = jax.lax.map(lambda tile: _irls_lanes(tile, inner), tiled)
        d = d.reshape(-1, 3)[:count]
        return jnp.where(jnp.isfinite(d), d, -g)

    def along(d):
        return _along(jac, d.astype(e.dtype))

    def value(r):
        return _model_value(r, weights, quadratic)

    def body(_, d):
        r = e + along(d)
        omega = weights / jnp.maximum(jnp.abs(r), floor)
        if quadratic is not None:
            omega = jnp.where(quadratic, 2.0 * weights, omega)
        slope = omega * r  # the trapezoid gradient's coefficient (w sign(r) on L1 rows)
        # one reduction per entry (stacked, as in _irls_lanes, they cost 136-141 -> 154-168 ms
        # per iteration)
        crossing, correction = segment_model(r, jac, weights, links)
        majoriser = [jnp.sum(omega * jac[i] * jac[j], -1) for i, j in _PAIRS]
        gradient = [jnp.sum(slope * jac[i], -1) for i in range(3)]
        smooth = [jnp.sum(correction * jac[i], -1) for i in range(3)]
        if quadratic is not None:  # L2 rows: their own (exact) curvature in the Newton model
            exact = jnp.where(quadratic, omega, 0.0)
            crossing = crossing + jnp.stack(
                [jnp.sum(exact * jac[i] * jac[j], -1) for i, j in _PAIRS]
            )
        majoriser = jnp.stack(majoriser).astype(theta.dtype)
        gradient = jnp.stack(gradient).astype(theta.dtype)
        newton_h = crossing.astype(theta.dtype) + MAJORISER_SHARE * majoriser
        newton = _solve_device(
            _assemble(newton_h), (gradient + jnp.stack(smooth).astype(theta.dtype)).T, free
        )
        irls = _solve_device(_assemble(majoriser), gradient.T, free)
        ahead = along(newton)
        trials = jnp.stack([value(r + a * ahead) for a in MODEL_ALPHAS])  # (A, K)
        best = jnp.argmin(trials, axis=0)
        d_newton = d + alphas[best].astype(d.dtype)[:, None] * newton
        better = value(r + along(irls)) < jnp.min(trials, axis=0)
        return jnp.where(better[:, None], d + irls, d_newton)

    d = jax.lax.fori_loop(0, inner, body, jnp.zeros_like(theta))
    return jnp.where(jnp.isfinite(d), d, -g)


@partial(jax.jit, inline=True)
def _along(jac, d):
    """The residuals' change ``J d`` per row, ``(K, n)``, for steps ``d (K, 3)``."""
    return jac[0] * d[:, :1] + jac[1] * d[:, 1:2] + jac[2] * d[:, 2:]


@partial(jax.jit, inline=True)
def _model_value(r, weights, quadratic):
    """The model's objective ``(K,)`` at residuals ``r (K, n)``: ``sum w |r|`` (``w r^2`` on
    the rows ``quadratic`` marks, if any)."""
    magnitude = jnp.abs(r)
    if quadratic is not None:
        magnitude = jnp.where(quadratic, r * r, magnitude)
    return jnp.sum(weights * magnitude, -1)


#: The IRLS step runs over tiles of this many lanes (``jax.lax.map``), each through all its
#: reweighted solves while its rows are in cache: a refinement evaluation of 864 lanes x 257
#: rows (objective, linearisation and step) 32.5-33.8 -> 25.8-27.2 ms (minimum of 15,
#: ``benchmarks/step_timing.py``, 2026-12-15), bit-identical (each lane's sums are the same
#: row reductions whatever the tile); the Newton step gained nothing (``benchmarks/README.md``).
IRLS_TILE = 32


def _lane_tiles(parts, tile: int):
    """Lane-major arrays (lanes first; ``None`` passes through) cut into ``(tiles, tile,
    ...)``, the last tile padded with copies of the first lane."""
    count = next(x for x in parts if x is not None).shape[0]
    pad = -count % tile

    def cut(x):
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)])
        return x.reshape((-1, tile) + x.shape[1:])

    return tuple(None if x is None else cut(x) for x in parts)


def _irls_lanes(tile, inner: int):
    """``inner`` IRLS solves for the lanes of ``tile = (e, jac_0, jac_1, jac_2, weights,
    quadratic or None, free)``, each ``(K, n)`` but ``free (K, 3)``: the step ``(K, 3)`` from
    0."""
    e, *jac, weights, quadratic, free = tile
    floor = jnp.asarray(IRLS_FLOOR, e.dtype)

    def body(_, d):
        d_model = d.astype(e.dtype)
        r = e + (jac[0] * d_model[:, :1] + jac[1] * d_model[:, 1:2] + jac[2] * d_model[:, 2:])
        omega = weights / jnp.maximum(jnp.abs(r), floor)
        if quadratic is not None:
            omega = jnp.where(quadratic, 2.0 * weights, omega)
        slope = omega * r
        # one fused pass over the rows: summed one reduction per entry (as the Newton step
        # does) a lane's result came to depend on its batch (1/(s+1)^3 Kp 3e-5 apart alone
        # and in a batch of three, test_api)
        products = [omega * jac[i] * jac[j] for i, j in _PAIRS] + [slope * jac[i] for i in range(3)]
        sums = jnp.sum(jnp.stack(products), axis=-1).astype(free.dtype)  # (9, K)
        return d + _solve_device(_assemble(sums[:6]), sums[6:].T, free)

    return jax.lax.fori_loop(0, inner, body, jnp.zeros_like(free))


def model_chain(spec: KernelSpec, rows: int, frequencies: int) -> np.ndarray:
    """``(rows - 1,)``: whether model rows ``i`` and ``i+1`` are consecutive samples of one
    time block (the time blocks come first, each with the same number of rows; then the
    frequency block's ``2 frequencies`` rows and the noise row, see
    :func:`sostiae_jax.objective.linearise`)."""
    blocks = sum(1 for name in block_names(spec) if name in TIME_BLOCKS)
    other = (2 * frequencies if spec.use_freq else 0) + (1 if spec.use_noise else 0)
    per_block = (rows - other) // blocks
    index = np.arange(rows - 1)
    return (index < per_block * blocks) & ((index + 1) % per_block != 0)


@jit(static_argnames=("spec", "inner", "newton"))
def linearise_step(
    arrays,
    theta,
    spec: KernelSpec,
    weights,
    quadratic,
    lower,
    upper,
    inner: int = INNER_ITERATIONS,
    newton: bool = False,
    values_only=False,
    shifted=None,
):
    """The objective at theta ``(G, L, 3)`` and the Gauss-Newton step from there, in one
    jitted call (no residuals leave the device): ``(f (G L,), step (G L, 3), values (S, G
    L))``, ``values`` the objective at each point the linearisation simulates: theta and the
    three shifted points of the forward differences (``S = 4``; on the model grid where
    ``spec.model_steps``, see :func:`~sostiae_jax.objective.linearisation_values`), or, on
    the polish's path (``newton`` on a grid with ``spec.model_steps``), theta alone on the
    full grid (``S = 1``, ``f`` itself).

    For a group whose problems are single lanes: ``weights`` and ``quadratic`` (or ``None``:
    every row L1) are the model rows' ``(n, G L)``, ``lower`` and ``upper`` the bounds
    ``(G L, 3)``. ``newton``: the Newton step on the interpolated model (the polish, see the
    module docstring), else the IRLS step that :func:`gauss_newton_step` computes on the host.

    ``values_only`` (a traced flag): a zero step, in a branch of the same program that skips
    the step, and on the polish's path the model too, so that the objective alone costs about
    what the objective's own program would (:func:`~sostiae_jax.objective.objective`'s
    value): the polish's program also ranks the candidates it is to polish
    (``search.report_values``). ``shifted (3, G, L, 3)`` (off the polish's path): the three
    other points simulated, by default those of the forward differences
    (:func:`~sostiae_jax.objective.shifted_points`, which the search passes itself), so that
    the screen can pass other points to the refinement's program and read their ``values``
    (``search.search_values``). With both, a cold process compiles no objective program for
    single-lane problems (set (a): three programs instead of five, ``benchmarks/README.md``).
    A call with and one without either keyword are two programs: pass each always or never.
    """
    flat = theta.reshape(-1, 3)
    if newton and spec.model_steps:
        f = primal_objective(arrays, theta, spec)

        def full(_):
            lin = linearisation(arrays, theta, spec, f)
            chain = model_chain(spec, lin.r.shape[0], arrays.points.shape[1])
            step = _device_step(lin, weights, quadratic, flat, lower, upper, inner, chain)
            return lin.f.reshape(-1), step

        def objective_alone(_):
            return f.reshape(-1), jnp.zeros_like(flat)

        f_out, step = jax.lax.cond(values_only, objective_alone, full, None)
        return f_out, step, f.reshape(1, -1)
    lin, values = linearisation_values(arrays, theta, spec, None, shifted)
    chain = model_chain(spec, lin.r.shape[0], arrays.points.shape[1]) if newton else None

    def step_of(_):
        return _device_step(lin, weights, quadratic, flat, lower, upper, inner, chain)

    step = jax.lax.cond(values_only, lambda _: jnp.zeros_like(flat), step_of, None)
    return lin.f.reshape(-1), step, values.reshape(values.shape[0], -1)


def projected_gauss_newton(
    evaluate: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    theta0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    iterations: int,
    patience: int = 4,
    tolerance: float = 1e-10,
    solve: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Batched projected Gauss-Newton with backtracking.

    ``evaluate(theta (P, 3), active (P,)) -> (f (P,), step (P, 3))`` evaluates the problems at
    once (one jitted call); it may leave out the converged ones (``active`` False: their values
    are not used), which is how :func:`sostiae_jax.search.refine` saves the work of frozen
    lanes. Each tries ``clip(theta + alpha step, lower, upper)``; the trial is kept only if
    ``f`` falls (so ``f`` never rises) and then brings the next step with it; otherwise ``alpha``
    is quartered. ``alpha`` doubles (up to 1) after a success. A problem has converged after
    ``patience`` tries in a row that gained less than ``tolerance`` relative and is then frozen
    (so that its result does not depend on the rest of its batch); a problem whose step is
    zero is frozen at once, with the same result: every try would evaluate its current point
    again (the polish of the 264-case grid spent 2027 lane-evaluations with those tries and
    1645 without, ``benchmarks/search_knobs.py``). Problems that ``solve (P,)`` marks False
    (a chunk's padding) are frozen from the start and never evaluated as active (their ``f``
    is whatever ``evaluate`` gives for them). The loop ends when every problem has
    converged, or after ``iterations`` evaluations. Returns ``(theta, f, evaluations)``.
    """
    theta = np.clip(np.asarray(theta0, dtype=np.float64), lower, upper)
    solve = np.ones(theta.shape[0], dtype=bool) if solve is None else np.asarray(solve, bool)
    f, step = evaluate(theta, solve)
    alpha = np.ones(theta.shape[0])
    stalls = np.where(solve & np.isfinite(f) & np.any(step != 0.0, axis=1), 0, patience)
    done = 0
    for iteration in range(1, iterations + 1):
        if np.all(stalls >= patience):
            break
        done = iteration
        trial = np.clip(theta + alpha[:, None] * step, lower, upper)
        f_t, step_t = evaluate(trial, stalls < patience)
        accept = np.isfinite(f_t) & (f_t < f) & (stalls < patience)
        with np.errstate(invalid="ignore"):  # inf - inf where a frozen lane was left out
            gained = accept & (f - f_t > tolerance * np.abs(f))
        stalls = np.where(gained, 0, stalls + 1)
        theta = np.where(accept[:, None], trial, theta)
        f = np.where(accept, f_t, f)
        step = np.where(accept[:, None], step_t, step)
        alpha = np.where(accept, np.minimum(1.0, 2.0 * alpha), alpha * 0.25)
        stalls = np.where(np.any(step != 0.0, axis=1), stalls, patience)
    return theta, f, done
