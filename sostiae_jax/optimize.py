"""The batched search: the objective, its linearisation and a projected Gauss-Newton method.

The decision variables are normalised gains ``theta``: ``Kp = theta_0 kappa``,
``Ki = theta_1 kappa / tau``, ``Kd = theta_2 kappa tau``, with ``kappa = 1/|G(j/tau)|`` and
``tau = Ts`` per case (see :func:`sostiae_jax.api.gain_scale`). The paper's time- and gain-scaling
symmetries make the optimum ``theta`` of order one for any plant.

Work is laid out in *lanes*: a call takes theta ``(G, B, 3)``, ``G`` points for each of the ``B``
cases of a chunk, and runs all ``G B`` closed loops as one batch (point-major, so targets and
weights broadcast). The objective is eq. (4), the trapezoidal IAE between the target and the
response, plus an optional Ms penalty (:func:`objective_batch`).
:func:`objective_and_jacobian` adds the Jacobian ``dy/dtheta`` by forward differences (four
points per lane in the same pass); :func:`gauss_newton_step` (NumPy) turns it into a step that
minimises the linearised L1 objective by iteratively reweighted least squares, with gains on a
bound held; :func:`projected_gauss_newton` iterates with backtracking, per lane, and never lets the
objective rise. On the paper's plants it reaches the optimum in about 30 iterations where
projected Adam needed hundreds and BFGS stalls at the L1 objective's kinks
(``benchmarks/README.md``).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .lanes import step_response_lanes
from .simulate import LoopArrays, delay_step_response, step_response

__all__ = [
    "CaseArrays",
    "SensitivityArrays",
    "objective_batch",
    "Linearisation",
    "objective_and_jacobian",
    "gauss_newton_step",
    "model_stride",
    "projected_gauss_newton",
    "simulate_batch",
]

#: Responses are clipped to +-Y_CLIP inside the objective so that it stays finite.
Y_CLIP = 1e6


class CaseArrays(NamedTuple):
    """One batch of cases: the loop, the target on the grid, the trapezoid weights, scales."""

    loop: LoopArrays  # leaves with a leading case axis B
    target: jax.Array  # (B, N+1) target response on the grid
    weights: jax.Array  # (B, N+1) trapezoid weights (zero past each case's horizon)
    scale: jax.Array  # (B, 3) gains = theta * scale
    sensitivity: SensitivityArrays  # the Ms limit (disabled where ms_max = 0)


class SensitivityArrays(NamedTuple):
    """An optional limit on the maximum sensitivity ``Ms = max |1/(1 + C G)|``, per case.

    ``plant`` holds ``G(jw) e^{-jwL}`` (exact delay) on the frequencies ``omega``, both
    ``(B, K)``; ``ms_max`` is ``(B,)``, 0 where there is no limit; ``weight`` ``(B,)`` scales the
    penalty ``weight * sum_k relu(|S(jw_k)| - ms_max)^2`` added to the objective.
    """

    omega: jax.Array
    plant: jax.Array
    ms_max: jax.Array
    weight: jax.Array


def _response(loop: LoopArrays, gains, n_steps: int, ring: int):
    if ring == 0:
        return step_response(loop, gains, n_steps)
    return delay_step_response(loop, gains, n_steps, ring)


def _ms_residuals(loop: LoopArrays, sensitivity: SensitivityArrays, gains):
    """``sqrt(weight) relu(|S(jw_k)| - ms_max)`` per frequency, ``(K,)``; zero without a limit."""
    kp, ki, kd = gains[0], gains[1], gains[2]
    s = 1j * sensitivity.omega
    tf = jnp.where(loop.filtered > 0, loop.tf, 1.0)
    controller = kp + ki / s + loop.ideal * kd * s + loop.filtered * kd * s / (tf * s + 1.0)
    magnitude = jnp.abs(1.0 / (1.0 + controller * sensitivity.plant))
    excess = jnp.maximum(magnitude - sensitivity.ms_max, 0.0)
    excess = jnp.where(jnp.isfinite(excess), excess, 0.0)
    return jnp.where(sensitivity.ms_max > 0, jnp.sqrt(sensitivity.weight) * excess, 0.0)


@partial(jax.jit, static_argnames=("n_steps", "ring"))
def simulate_batch(cases: CaseArrays, gains, n_steps: int, ring: int):
    """Responses for gains ``(B, 3)`` (absolute units) -> ``(B, N+1)``."""
    return jax.vmap(partial(_response, n_steps=n_steps, ring=ring))(cases.loop, gains)


#: Relative step of the forward differences: ``theta_i + FD_STEP max(1, |theta_i|)``.
FD_STEP = 1e-7


#: Floor on ``|e|`` in the reweighting of the L1 objective (response units).
IRLS_FLOOR = 1e-9
#: Grid samples (about) over which the Gauss-Newton model is summed (:func:`gauss_newton_step`)
#: during the search, and on the reporting grid.
MODEL_SAMPLES = 256
POLISH_SAMPLES = 1024
#: Reweighted least-squares solves of the linearised L1 problem per Gauss-Newton step (search,
#: reporting grid).
INNER_ITERATIONS = 4
POLISH_INNER = 4
#: Levenberg damping (relative to the diagonal) of those solves.
DAMPING = 1e-6
#: Precision of the Gauss-Newton model's grid arrays (the objective itself is always float64).
MODEL_DTYPE = np.float32


def _residuals(cases: CaseArrays, theta, n_steps: int, ring: int, use_ms: bool):
    """Residuals at theta ``(G, B, 3)``: ``G`` points for each of the ``B`` cases.

    Returns ``e = target - y`` ``(N+1, G, B)``, Ms residuals ``(F, G, B)`` and ``ok (G, B)``.
    Lanes are point-major (lane ``g B + b`` is point ``g`` of case ``b``), so the target and
    weights broadcast over points instead of being gathered. Without dead time the response
    comes from the batch-last kernel (:func:`sostiae_jax.lanes.step_response_lanes`), with dead
    time from the reference kernel, ``vmap``-ped. ``use_ms`` (static) is False when no case has
    an Ms limit (the Ms residuals are then empty, ``F = 0``).
    """
    groups, count = theta.shape[:2]
    loop = jax.tree_util.tree_map(
        lambda leaf: jnp.tile(leaf, (groups,) + (1,) * (leaf.ndim - 1)), cases.loop
    )
    gains = (theta * cases.scale[None]).reshape(groups * count, 3)
    if ring == 0:
        y, ok = step_response_lanes(loop, gains, n_steps)
    else:
        y = jax.vmap(partial(_response, n_steps=n_steps, ring=ring))(loop, gains).T
        ok = jnp.ones(groups * count, dtype=bool)
    y = jnp.clip(y, -Y_CLIP, Y_CLIP).reshape(n_steps + 1, groups, count)
    ok = ok.reshape(groups, count) & jnp.all(jnp.isfinite(y), axis=0)
    if use_ms:
        sensitivity = jax.tree_util.tree_map(
            lambda leaf: jnp.tile(leaf, (groups,) + (1,) * (leaf.ndim - 1)), cases.sensitivity
        )
        penalty = jax.vmap(_ms_residuals)(loop, sensitivity, gains).T
        penalty = penalty.reshape(-1, groups, count)
    else:
        penalty = jnp.zeros((0, groups, count), dtype=y.dtype)
    return cases.target.T[:, None, :] - y, penalty, ok


def _objective(cases: CaseArrays, err, pen, ok):
    f = jnp.sum(cases.weights.T[:, None, :] * jnp.abs(err), axis=0) + jnp.sum(pen**2, axis=0)
    return jnp.where(ok & jnp.isfinite(f), f, jnp.inf)


@partial(jax.jit, static_argnames=("n_steps", "ring", "use_ms"))
def objective_batch(cases: CaseArrays, theta, n_steps: int, ring: int, use_ms: bool):
    """The objective at theta ``(G, B, 3)`` (``G`` points per case) -> ``(G, B)``.

    ``inf`` where the response or the objective is not finite.
    """
    return _objective(cases, *_residuals(cases, theta, n_steps, ring, use_ms))


@partial(jax.jit, static_argnames=("n_steps", "ring", "use_ms", "samples"))
def objective_and_jacobian(
    cases: CaseArrays, theta, n_steps: int, ring: int, use_ms: bool, samples: int = MODEL_SAMPLES
):
    """The objective at theta ``(G, B, 3)`` with what a Gauss-Newton step needs.

    The Jacobian ``J = dy/dtheta`` comes from forward differences (the primal and three shifted
    points in one pass). Returns a :class:`Linearisation` whose grid arrays are taken on every
    ``model_stride(n_steps, samples)``-th sample (the model may be coarse; the objective ``f``
    and its forward-difference gradient ``g`` are exact). Non-finite points get ``f = inf``.
    """
    groups, count = theta.shape[:2]
    step_fd = FD_STEP * jnp.maximum(1.0, jnp.abs(theta))
    eye = jnp.eye(3, dtype=theta.dtype)
    points = jnp.concatenate([theta] + [theta + step_fd * eye[i] for i in range(3)])
    err, pen, ok = _residuals(cases, points, n_steps, ring, use_ms)
    values = _objective(cases, err, pen, ok).reshape(4, groups, count)
    f = values[0]
    inv_step = 1.0 / jnp.moveaxis(step_fd, -1, 0)  # (3, G, B)
    grads = jnp.stack([(values[i + 1] - f) * inv_step[i] for i in range(3)], -1)
    err = err[:: model_stride(n_steps, samples)].reshape(-1, 4, groups, count)
    pen = pen.reshape(pen.shape[0], 4, groups, count)
    e0, p0 = err[:, 0], pen[:, 0]
    jac = jnp.stack([(e0 - err[:, i + 1]) * inv_step[i] for i in range(3)])
    jac_pen = jnp.stack([(pen[:, i + 1] - p0) * inv_step[i] for i in range(3)])
    bad = ~jnp.isfinite(f) | ~jnp.all(jnp.isfinite(grads), axis=-1)
    e0, jac = e0.astype(MODEL_DTYPE), jac.astype(MODEL_DTYPE)  # the model's precision
    return Linearisation(jnp.where(bad, jnp.inf, f), grads, e0, jac, p0, jac_pen)


class Linearisation(NamedTuple):
    """The objective at ``G x B`` points and its linearisation (see
    :func:`objective_and_jacobian`): ``f (G, B)``, ``g (G, B, 3)``, residuals ``e (n, G, B)``
    and ``J (3, n, G, B)`` on the model samples, Ms residuals ``p (F, G, B)``, ``J_p (3, F, G, B)``.
    """

    f: jax.Array
    g: jax.Array
    e: jax.Array
    jac: jax.Array
    p: jax.Array
    jac_p: jax.Array


def model_stride(n_steps: int, samples: int = MODEL_SAMPLES) -> int:
    """Every how many grid samples the Gauss-Newton model is summed (about ``samples``)."""
    return max(1, (n_steps + 1) // samples)


def gauss_newton_step(
    lin: Linearisation,
    weights: np.ndarray,
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    inner: int = INNER_ITERATIONS,
) -> np.ndarray:
    """A step ``d (K, 3)`` that minimises the linearised objective, on the host (NumPy).

    Lanes are flattened (``K = G B``). ``d`` minimises ``sum w |e - J d| + sum (p + J_p d)^2``
    over the free gains (a gain on a bound whose descent direction points out of the box is
    held) by ``inner`` iteratively reweighted least-squares solves, weights
    ``w / max(|e - J d|, IRLS_FLOOR)``, with a light Levenberg damping. ``weights (n, K)`` are
    the trapezoid weights on the model samples (scaled by the stride).
    """
    count = theta.shape[0]
    e = np.asarray(lin.e).reshape(-1, count)  # (n, K)
    jac = np.asarray(lin.jac).reshape(3, -1, count)  # (3, n, K)
    p = np.asarray(lin.p).reshape(-1, count)  # (F, K)
    jac_p = np.asarray(lin.jac_p).reshape(3, -1, count)  # (3, F, K)
    g = np.asarray(lin.g).reshape(count, 3)
    pen_gram = 2.0 * np.einsum("ifk,jfk->kij", jac_p, jac_p)
    pen_rhs = -2.0 * np.einsum("ifk,fk->ki", jac_p, p)
    pinned = (lower >= upper) | ((theta <= lower) & (g > 0)) | ((theta >= upper) & (g < 0))
    free = (~pinned).astype(np.float64)
    eye = np.eye(3)
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    d = np.zeros_like(theta)
    with np.errstate(all="ignore"):
        for _ in range(inner):
            d_model = d.astype(e.dtype)
            r = e - (jac[0] * d_model[:, 0] + jac[1] * d_model[:, 1] + jac[2] * d_model[:, 2])
            omega = weights / np.maximum(np.abs(r), e.dtype.type(IRLS_FLOOR))
            weighted = jac * omega
            gram = np.empty((count, 3, 3))
            for i, j in pairs:
                gram[:, i, j] = gram[:, j, i] = np.einsum("nk,nk->k", weighted[i], jac[j])
            gram += pen_gram
            rhs = np.einsum("ink,nk->ki", weighted, e).astype(np.float64) + pen_rhs
            diag = np.einsum("kii->ki", gram)
            scale = np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300)
            system = gram + DAMPING * scale[:, :, None] * eye
            system = free[:, :, None] * system * free[:, None, :] + (1 - free)[:, :, None] * eye
            system = np.where(np.isfinite(system), system, 0.0) + 1e-300 * eye
            rhs = free * np.where(np.isfinite(rhs), rhs, 0.0)
            d = np.linalg.solve(system, rhs[..., None])[..., 0]
    return np.where(np.isfinite(d), d, -g)


def projected_gauss_newton(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    theta0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    iterations: int,
    patience: int = 4,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Batched projected Gauss-Newton with backtracking (see :func:`gauss_newton_step`).

    ``evaluate(theta (K, 3)) -> (f (K,), step (K, 3))`` evaluates every lane at once (one
    jitted call). Each lane tries ``clip(theta + alpha step, lower, upper)``; the trial is kept
    only if ``f`` falls (so ``f`` never rises) and then brings the next step with it; otherwise
    ``alpha`` is quartered. ``alpha`` doubles (up to 1) after a success. A lane has converged
    after ``patience`` tries in a row that gained less than 1e-10 relative and is then frozen (so
    a lane's result does not depend on the other lanes of its batch); the loop ends when every
    lane has converged, or after ``iterations`` evaluations. Returns ``(theta, f, evaluations)``.
    """
    theta = np.clip(np.asarray(theta0, dtype=np.float64), lower, upper)
    f, step = evaluate(theta)
    alpha = np.ones(theta.shape[0])
    stalls = np.where(np.isfinite(f), 0, patience)
    done = 0
    for iteration in range(1, iterations + 1):
        done = iteration
        trial = np.clip(theta + alpha[:, None] * step, lower, upper)
        f_t, step_t = evaluate(trial)
        # a converged lane is frozen, so that every lane's path is independent of its batch
        accept = np.isfinite(f_t) & (f_t < f) & (stalls < patience)
        gained = accept & (f - f_t > 1e-10 * np.abs(f))
        stalls = np.where(gained, 0, stalls + 1)
        theta = np.where(accept[:, None], trial, theta)
        f = np.where(accept, f_t, f)
        step = np.where(accept[:, None], step_t, step)
        alpha = np.where(accept, np.minimum(1.0, 2.0 * alpha), alpha * 0.25)
        if np.all(stalls >= patience):
            break
    return theta, f, done
