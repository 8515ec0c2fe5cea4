"""A batched projected Gauss-Newton method for sums of weighted L1 and L2 residuals (NumPy).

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
that simulates the points (:func:`linearise_step`: the same reweighted solves in ``jax.numpy``,
one fused pass over the model rows each), so no residuals go back to the host between
iterations; robust problems take the host step.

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

from .objective import KernelSpec, Linearisation, linearise

__all__ = [
    "Members",
    "aggregate",
    "gauss_newton_step",
    "linearise_step",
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
    NumPy on the host, ``jax.numpy`` in :func:`linearise_step`)."""
    eye = xp.eye(3)
    diag = xp.einsum("...ii->...i", hessian)
    scale = xp.maximum(diag, 1e-12 * diag.max(axis=-1, keepdims=True) + 1e-300)
    system = hessian + DAMPING * scale[..., :, None] * eye
    system = free[..., :, None] * system * free[..., None, :] + (1 - free)[..., :, None] * eye
    system = xp.where(xp.isfinite(system), system, 0.0) + 1e-300 * eye
    rhs = free * xp.where(xp.isfinite(gradient), gradient, 0.0)
    return -xp.linalg.solve(system, rhs[..., None])[..., 0]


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


def _device_step(lin: Linearisation, weights, quadratic, theta, lower, upper, inner: int):
    """:func:`gauss_newton_step` for one group of single-lane problems, in ``jax.numpy``:
    ``theta``, ``lower``, ``upper`` ``(K, 3)`` with ``K`` the flattened lanes of ``lin``."""
    count = theta.shape[0]
    # lane-major (K, n) rows, materialised once: XLA would otherwise recompute the residuals
    # (a gather from the responses) inside every reweighted solve
    e, jac = jax.lax.optimization_barrier(
        (lin.r.reshape(-1, count).T, jnp.swapaxes(lin.jac.reshape(3, -1, count), 1, 2))
    )
    weights = weights.T
    quadratic = None if quadratic is None else quadratic.T
    g = lin.g.reshape(count, 3)
    pinned = (lower >= upper) | ((theta <= lower) & (g > 0)) | ((theta >= upper) & (g < 0))
    free = (~pinned).astype(theta.dtype)
    floor = jnp.asarray(IRLS_FLOOR, e.dtype)

    def body(_, d):
        d_model = d.astype(e.dtype)
        r = e + (jac[0] * d_model[:, :1] + jac[1] * d_model[:, 1:2] + jac[2] * d_model[:, 2:])
        omega = weights / jnp.maximum(jnp.abs(r), floor)
        if quadratic is not None:
            omega = jnp.where(quadratic, 2.0 * weights, omega)
        products = [omega * jac[i] * jac[j] for i, j in _PAIRS] + [
            omega * jac[i] * r for i in range(3)
        ]
        sums = jnp.sum(jnp.stack(products), axis=-1).astype(theta.dtype)  # one pass: (9, K)
        hessian = jnp.stack(
            [
                jnp.stack([sums[_PAIRS.index((min(i, j), max(i, j)))] for j in range(3)], -1)
                for i in range(3)
            ],
            -2,
        )
        return d + _solve(hessian, sums[6:].T, free, xp=jnp)

    d = jax.lax.fori_loop(0, inner, body, jnp.zeros_like(theta))
    return jnp.where(jnp.isfinite(d), d, -g)


@partial(jax.jit, static_argnames=("spec", "inner"))
def linearise_step(
    arrays,
    theta,
    spec: KernelSpec,
    weights,
    quadratic,
    lower,
    upper,
    inner: int = INNER_ITERATIONS,
):
    """The objective at theta ``(G, L, 3)`` and the Gauss-Newton step from there, in one
    jitted call (no residuals leave the device): ``(f (G L,), step (G L, 3))``.

    For a group whose problems are single lanes (``members=None`` in
    :func:`gauss_newton_step`, which computes the same step on the host): ``weights`` and
    ``quadratic`` (or ``None``: every row L1) are the model rows' ``(n, G L)``, ``lower`` and
    ``upper`` the bounds ``(G L, 3)``.
    """
    lin = linearise(arrays, theta, spec)
    flat = theta.reshape(-1, 3)
    step = _device_step(lin, weights, quadratic, flat, lower, upper, inner)
    return lin.f.reshape(-1), step


def projected_gauss_newton(
    evaluate: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    theta0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    iterations: int,
    patience: int = 4,
    tolerance: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Batched projected Gauss-Newton with backtracking.

    ``evaluate(theta (P, 3), active (P,)) -> (f (P,), step (P, 3))`` evaluates the problems at
    once (one jitted call); it may leave out the converged ones (``active`` False: their values
    are not used), which is how :func:`sostiae_jax.search.refine` saves the work of frozen
    lanes. Each tries ``clip(theta + alpha step, lower, upper)``; the trial is kept only if
    ``f`` falls (so ``f`` never rises) and then brings the next step with it; otherwise ``alpha``
    is quartered. ``alpha`` doubles (up to 1) after a success. A problem has converged after
    ``patience`` tries in a row that gained less than ``tolerance`` relative and is then frozen
    (so that its result does not depend on the rest of its batch); the loop ends when every
    problem has converged, or after ``iterations`` evaluations. Returns ``(theta, f,
    evaluations)``.
    """
    theta = np.clip(np.asarray(theta0, dtype=np.float64), lower, upper)
    f, step = evaluate(theta, np.ones(theta.shape[0], dtype=bool))
    alpha = np.ones(theta.shape[0])
    stalls = np.where(np.isfinite(f), 0, patience)
    done = 0
    for iteration in range(1, iterations + 1):
        if np.all(stalls >= patience):
            break
        done = iteration
        trial = np.clip(theta + alpha[:, None] * step, lower, upper)
        f_t, step_t = evaluate(trial, stalls < patience)
        accept = np.isfinite(f_t) & (f_t < f) & (stalls < patience)
        gained = accept & (f - f_t > tolerance * np.abs(f))
        stalls = np.where(gained, 0, stalls + 1)
        theta = np.where(accept[:, None], trial, theta)
        f = np.where(accept, f_t, f)
        step = np.where(accept[:, None], step_t, step)
        alpha = np.where(accept, np.minimum(1.0, 2.0 * alpha), alpha * 0.25)
    return theta, f, done
