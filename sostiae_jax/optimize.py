"""The batched search: projected Adam on normalised gains, for all cases x starts at once.

The decision variables are normalised gains ``theta``: ``Kp = theta_0 kappa``,
``Ki = theta_1 kappa / tau``, ``Kd = theta_2 kappa tau``, with ``kappa = 1/|G(j/tau)|`` and
``tau = Ts`` per case (see :func:`sostiae_jax.api.gain_scale`). The paper's time- and gain-scaling
symmetries make the optimum ``theta`` of order one for any plant, so one learning rate serves all.

Each step is ``optax.chain(optax.zero_nans(), optax.adam(schedule))`` followed by
``optax.projections.projection_box`` onto ``[lower, upper]``; every (case, start) keeps the best
point it has visited, so a start that wanders into an unstable region loses nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .simulate import LoopArrays, delay_step_response, step_response

__all__ = [
    "CaseArrays",
    "SensitivityArrays",
    "SearchOutput",
    "search",
    "simulate_batch",
    "value_and_grad_batch",
    "projected_bfgs",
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


class SearchOutput(NamedTuple):
    """Per (case, start): the best point visited and its objective, and the last point."""

    best_theta: jax.Array  # (B, S, 3)
    best_loss: jax.Array  # (B, S)
    last_theta: jax.Array  # (B, S, 3)
    last_loss: jax.Array  # (B, S)


def _response(loop: LoopArrays, gains, n_steps: int, ring: int):
    if ring == 0:
        return step_response(loop, gains, n_steps)
    return delay_step_response(loop, gains, n_steps, ring)


def _ms_penalty(loop: LoopArrays, sensitivity: SensitivityArrays, gains):
    """Penalty on ``|S(jw)|`` above ``ms_max`` (zero where there is no limit)."""
    kp, ki, kd = gains[0], gains[1], gains[2]
    s = 1j * sensitivity.omega
    tf = jnp.where(loop.filtered > 0, loop.tf, 1.0)
    controller = kp + ki / s + loop.ideal * kd * s + loop.filtered * kd * s / (tf * s + 1.0)
    magnitude = jnp.abs(1.0 / (1.0 + controller * sensitivity.plant))
    excess = jnp.maximum(magnitude - sensitivity.ms_max, 0.0)
    penalty = sensitivity.weight * jnp.sum(jnp.where(jnp.isfinite(excess), excess, 0.0) ** 2)
    return jnp.where(sensitivity.ms_max > 0, penalty, 0.0)


def _case_objective(loop, target, weights, scale, sensitivity, theta, n_steps: int, ring: int):
    """eq. (4): trapezoidal IAE between the target and the response, for one case and start,
    plus the Ms penalty where a limit is set."""
    y = _response(loop, theta * scale, n_steps, ring)
    y = jnp.clip(y, -Y_CLIP, Y_CLIP)
    return jnp.sum(weights * jnp.abs(target - y)) + _ms_penalty(loop, sensitivity, theta * scale)


def _batched_objective(cases: CaseArrays, theta, n_steps: int, ring: int):
    """Objective for theta ``(B, S, 3)``; returns ``(B, S)``."""
    per_start = jax.vmap(
        partial(_case_objective, n_steps=n_steps, ring=ring),
        in_axes=(None, None, None, None, None, 0),
    )
    per_case = jax.vmap(per_start, in_axes=(0, 0, 0, 0, 0, 0))
    return per_case(cases.loop, cases.target, cases.weights, cases.scale, cases.sensitivity, theta)


@partial(jax.jit, static_argnames=("n_steps", "ring"))
def simulate_batch(cases: CaseArrays, gains, n_steps: int, ring: int):
    """Responses for gains ``(B, 3)`` (absolute units) -> ``(B, N+1)``."""
    return jax.vmap(partial(_response, n_steps=n_steps, ring=ring))(cases.loop, gains)


@partial(jax.jit, static_argnames=("n_steps", "ring", "iterations"))
def search(
    cases: CaseArrays,
    theta0,
    lower,
    upper,
    learning_rate,
    n_steps: int,
    ring: int,
    iterations: int,
) -> SearchOutput:
    """Minimise eq. (4) from every start with projected Adam.

    Args:
      cases: the batch (leading axis B).
      theta0: ``(B, S, 3)`` starting points (normalised gains).
      lower, upper: ``(B, 1, 3)`` bounds on theta.
      learning_rate: peak Adam step (normalised units); a cosine schedule decays it to 1 %.
      n_steps, ring: static grid length and delay ring size (0 for the no-delay kernel).
      iterations: static number of Adam steps.
    """
    schedule = optax.cosine_decay_schedule(learning_rate, iterations, alpha=0.01)
    optimizer = optax.chain(optax.zero_nans(), optax.adam(schedule))

    def total(theta):
        losses = _batched_objective(cases, theta, n_steps, ring)
        finite = jnp.where(jnp.isfinite(losses), losses, 0.0)
        return jnp.sum(finite), losses

    value_and_grad = jax.value_and_grad(total, has_aux=True)

    def step(carry, _):
        theta, opt_state, best_theta, best_loss = carry
        (_, losses), grads = value_and_grad(theta)
        better = jnp.isfinite(losses) & (losses < best_loss)
        best_theta = jnp.where(better[..., None], theta, best_theta)
        best_loss = jnp.where(better, losses, best_loss)
        updates, opt_state = optimizer.update(grads, opt_state, theta)
        theta = optax.projections.projection_box(optax.apply_updates(theta, updates), lower, upper)
        return (theta, opt_state, best_theta, best_loss), None

    theta0 = optax.projections.projection_box(theta0, lower, upper)
    init = (theta0, optimizer.init(theta0), theta0, jnp.full(theta0.shape[:2], jnp.inf))
    (theta, _, best_theta, best_loss), _ = jax.lax.scan(step, init, None, length=iterations)
    last_loss = _batched_objective(cases, theta, n_steps, ring)
    better = jnp.isfinite(last_loss) & (last_loss < best_loss)
    best_theta = jnp.where(better[..., None], theta, best_theta)
    best_loss = jnp.where(better, last_loss, best_loss)
    return SearchOutput(best_theta, best_loss, theta, last_loss)


@partial(jax.jit, static_argnames=("n_steps", "ring"))
def value_and_grad_batch(cases: CaseArrays, theta, n_steps: int, ring: int):
    """The objective and its gradient for theta ``(B, S, 3)`` -> ``((B, S), (B, S, 3))``.

    Each element's objective depends only on its own theta, so the gradient of the sum is the
    per-element gradient. Non-finite values come back as inf with a zero gradient.
    """

    def total(th):
        losses = _batched_objective(cases, th, n_steps, ring)
        return jnp.sum(jnp.where(jnp.isfinite(losses), losses, 0.0)), losses

    (_, losses), grads = jax.value_and_grad(total, has_aux=True)(theta)
    bad = ~jnp.isfinite(losses)
    grads = jnp.where(bad[..., None] | ~jnp.isfinite(grads), 0.0, grads)
    return jnp.where(bad, jnp.inf, losses), grads


def projected_bfgs(
    evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    theta0: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """A batched projected BFGS method with backtracking, one batched evaluation per iteration.

    ``evaluate(theta (B, 3)) -> (f (B,), grad (B, 3))`` evaluates every element at once (a
    jitted call); the bookkeeping here is NumPy. Gains on a bound whose gradient points outward
    are held there (the active set); each element keeps its own inverse-Hessian estimate and
    step length, and stops when its step falls below 1e-10. A trial point is accepted only if
    it satisfies the Armijo condition, so ``f`` never rises. Returns ``(theta, f)``.
    """
    theta = np.clip(np.asarray(theta0, dtype=np.float64), lower, upper)
    batch = theta.shape[0]
    f, g = evaluate(theta)
    inverse = np.broadcast_to(np.eye(3), (batch, 3, 3)).copy()
    step = np.ones(batch)
    active = np.isfinite(f)
    for _ in range(iterations):
        if not active.any():
            break
        pinned = ((theta <= lower) & (g > 0)) | ((theta >= upper) & (g < 0)) | (lower >= upper)
        free = ~pinned
        direction = -np.einsum("bij,bj->bi", inverse, g * free) * free
        slope = np.sum(direction * g, axis=1)
        reset = slope >= 0
        if reset.any():
            inverse[reset] = np.eye(3)
            direction[reset] = -(g * free)[reset]
        trial = np.clip(theta + step[:, None] * direction, lower, upper)
        trial = np.where(active[:, None], trial, theta)
        f_trial, g_trial = evaluate(trial)
        moved = trial - theta
        accept = (
            active
            & np.isfinite(f_trial)
            & (f_trial <= f + 1e-4 * np.sum(g * moved, axis=1))
            & (f_trial < f)
        )
        s_vec = moved
        y_vec = g_trial - g
        curvature = np.sum(s_vec * y_vec, axis=1)
        update = accept & (curvature > 1e-12)
        if update.any():
            rho = 1.0 / curvature[update]
            eye = np.eye(3)
            left = eye - rho[:, None, None] * s_vec[update][:, :, None] * y_vec[update][:, None, :]
            right = eye - rho[:, None, None] * y_vec[update][:, :, None] * s_vec[update][:, None, :]
            inverse[update] = (
                left @ inverse[update] @ right
                + rho[:, None, None] * s_vec[update][:, :, None] * s_vec[update][:, None, :]
            )
        theta = np.where(accept[:, None], trial, theta)
        f = np.where(accept, f_trial, f)
        g = np.where(accept[:, None], g_trial, g)
        step = np.where(accept, 1.0, step * 0.25)
        active &= (step > 1e-10) & (np.abs(moved).max(axis=1) > 1e-13) | accept
    return theta, f
