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

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from .simulate import LoopArrays, delay_step_response, step_response

__all__ = ["CaseArrays", "SearchOutput", "objective_values", "search", "simulate_batch"]

#: Responses are clipped to +-Y_CLIP inside the objective so that it stays finite.
Y_CLIP = 1e6


class CaseArrays(NamedTuple):
    """One batch of cases: the loop, the target on the grid, the trapezoid weights, scales."""

    loop: LoopArrays  # leaves with a leading case axis B
    target: jax.Array  # (B, N+1) target response on the grid
    weights: jax.Array  # (B, N+1) trapezoid weights (zero past each case's horizon)
    scale: jax.Array  # (B, 3) gains = theta * scale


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


def _case_objective(loop, target, weights, scale, theta, n_steps: int, ring: int):
    """eq. (4): trapezoidal IAE between the target and the response, for one case and start."""
    y = _response(loop, theta * scale, n_steps, ring)
    y = jnp.clip(y, -Y_CLIP, Y_CLIP)
    return jnp.sum(weights * jnp.abs(target - y))


def _batched_objective(cases: CaseArrays, theta, n_steps: int, ring: int):
    """Objective for theta ``(B, S, 3)``; returns ``(B, S)``."""
    per_start = jax.vmap(
        partial(_case_objective, n_steps=n_steps, ring=ring), in_axes=(None, None, None, None, 0)
    )
    per_case = jax.vmap(per_start, in_axes=(0, 0, 0, 0, 0))
    return per_case(cases.loop, cases.target, cases.weights, cases.scale, theta)


@partial(jax.jit, static_argnames=("n_steps", "ring"))
def objective_values(cases: CaseArrays, theta, n_steps: int, ring: int):
    """The eq. (4) objective for every (case, start): theta ``(B, S, 3)`` -> ``(B, S)``."""
    return _batched_objective(cases, theta, n_steps, ring)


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
