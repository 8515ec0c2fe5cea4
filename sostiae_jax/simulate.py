"""The reference simulators: closed-loop responses to constant steps, one lane, differentiable.

Pure JAX on fixed shapes (no Python objects, no exceptions), meant to be ``vmap``-ped over lanes
and ``jit``-ted by the caller, and differentiable (``jax.grad``, ``jax.jvp``) in the gains and
the plant arrays: they build on ``jax.scipy.linalg.expm``. The fast paths (batch last) are in
:mod:`sostiae_jax.lanes`: for loops without a dead time, matching :func:`continuous_response` to
rounding, and with one, matching :func:`delay_response`.

Every simulator takes a :class:`LaneArrays` (one loop), ``gains = [Kp, Ki, Kd]``, ``exo = [r,
d]`` (constant setpoint and load steps for ``t > 0``) and the grid length, and returns ``(y, u)``
at ``t = 0, h, ..., n_steps h`` (right limits: ``y[0] = y(0+)``, ``u[0] = u(0+)``; the ideal
derivative's impulse at the step is not part of ``u``).

- :func:`continuous_response`: no dead time. For a constant input the zero-order-hold
  discretisation of the closed loop, ``[[Ad, Bd], [0, 1]] = expm([[A, B exo], [0, 0]] h)``, is
  exact at the samples; the grid step only enters the integrals. The recursion runs in blocks
  (a scan over block starts, one product for the samples inside), which keeps the sequential
  part short.
- :func:`delay_response`: an input dead time of ``delay_steps`` whole steps. The plant sees
  ``w(t) = (u + d)(t - L)``, known from the history, so over one step the loop is open in ``w``;
  with ``w`` linear between samples (a first-order hold; the jumps of ``u`` happen at samples)
  one block exponential gives the transition. Error O(h^2) in the smooth part of ``u``.
- :func:`sampled_response`: a sampled controller of period ``substeps * h`` (zero-order hold, a
  dead time of whole periods): the discrete loop at the controller's samples, and the plant's
  exact response between them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import expm

from .controller import continuous_law, sampled_law
from .loop import PlantArrays, continuous_loop, delay_loop, sampled_loop, sampled_outputs

__all__ = [
    "LaneArrays",
    "STATE_CLIP",
    "continuous_response",
    "delay_response",
    "delay_generator",
    "sampled_response",
    "plant_zoh",
]

#: States are clipped to +-STATE_CLIP so that an unstable trial point never overflows to inf.
STATE_CLIP = 1e12


class LaneArrays(NamedTuple):
    """One loop's arrays (a leading lane axis when batched).

    ``plant``: the realisation (padded to the batch's order); ``ideal``, ``filtered``: the
    structure's flags; ``tf``: the filter time constant (1 where unused); ``b``, ``c``: setpoint
    and derivative weights; ``h``: the grid step (s); ``delay_steps``: the dead time in grid
    steps (delay kernel) or in controller samples (sampled kernel), else 0; ``period``: the
    controller's sample time (sampled kernel; 0 otherwise).
    """

    plant: PlantArrays
    ideal: jax.Array
    filtered: jax.Array
    tf: jax.Array
    b: jax.Array
    c: jax.Array
    h: jax.Array
    delay_steps: jax.Array
    period: jax.Array


def _law(lane: LaneArrays, gains):
    return continuous_law(gains, lane.ideal, lane.filtered, lane.tf, lane.b, lane.c, xp=jnp)


def _powers(ad, bd, block: int):
    """``ad^j`` and ``sum_{i<j} ad^i bd`` for ``j = 0..block-1`` by doubling."""
    ns = ad.shape[0]
    powers = jnp.eye(ns)[None]
    offsets = jnp.zeros((1, ns))
    step_a, step_b = ad, bd
    while powers.shape[0] < block:
        powers = jnp.concatenate([powers, jnp.einsum("ij,kjl->kil", step_a, powers)])
        offsets = jnp.concatenate([offsets, offsets @ step_a.T + step_b])
        step_a, step_b = step_a @ step_a, step_a @ step_b + step_b
    return powers[:block], offsets[:block], step_a, step_b


def _blocked(x0, step_a, step_b, n_blocks: int):
    """Block starts of ``x[k+1] = step_a x[k] + step_b`` from ``x0``: ``(n_blocks, ns)``."""

    def body(x, _):
        return jnp.clip(step_a @ x + step_b, -STATE_CLIP, STATE_CLIP), x

    _, starts = jax.lax.scan(body, x0, None, length=n_blocks)
    return starts


def continuous_response(lane: LaneArrays, gains, exo, n_steps: int, block: int = 32):
    """``(y, u)`` without dead time, each ``(n_steps + 1,)`` (see the module docstring)."""
    loop = continuous_loop(lane.plant, _law(lane, gains), xp=jnp)
    ns = loop.a.shape[0]
    augmented = jnp.zeros((ns + 1, ns + 1)).at[:ns, :ns].set(loop.a).at[:ns, ns].set(loop.b @ exo)
    transition = expm(augmented * lane.h)
    ad, bd = transition[:ns, :ns], transition[:ns, ns]
    powers, offsets, ad_block, bd_block = _powers(ad, bd, block)
    n_blocks = -(-(n_steps + 1) // block)
    starts = _blocked(loop.jump * exo[0], ad_block, bd_block, n_blocks)
    states = jnp.einsum("jik,bk->bji", powers, starts) + offsets[None]  # (blocks, block, ns)
    states = states.reshape(-1, ns)[: n_steps + 1]
    return states @ loop.y_row + loop.y_exo @ exo, states @ loop.u_row + loop.u_exo @ exo


def delay_generator(loop, r):
    """``d/dt [z, w, slope, 1] = [[F, G, 0, H r], [0, 0, 1, 0], 0, 0] [z, w, slope, 1]``: the
    loop open in the delayed input ``w``, linear between samples, over one step (``loop`` a
    :class:`~sostiae_jax.loop.DelayLoop`, ``r`` the setpoint step)."""
    ns = loop.f.shape[0]
    big = jnp.zeros((ns + 3, ns + 3))
    big = big.at[:ns, :ns].set(loop.f).at[:ns, ns].set(loop.g).at[:ns, ns + 2].set(loop.h * r)
    return big.at[ns, ns + 1].set(1.0)


def delay_response(lane: LaneArrays, gains, exo, n_steps: int, ring: int):
    """``(y, u)`` with the exact input dead time ``lane.delay_steps * lane.h`` (>= 1 step).

    ``ring`` (static) must exceed the largest ``delay_steps`` of the batch. The delay line holds
    ``u + d`` with its left and right limits at each sample, so jumps are carried exactly.
    """
    loop = delay_loop(lane.plant, _law(lane, gains), xp=jnp)
    r, d = exo[0], exo[1]
    ns = loop.f.shape[0]
    transition = expm(delay_generator(loop, r) * lane.h)
    phi = transition[:ns, :ns]
    gamma_w, gamma_s, gamma_c = (
        transition[:ns, ns],
        transition[:ns, ns + 1],
        transition[:ns, ns + 2],
    )
    m = lane.delay_steps

    def row(weights, z, w):
        return weights[:ns] @ z + weights[ns] * w + weights[ns + 1] * r

    def delayed(buffer, k):
        return jnp.where(k - m >= 0, buffer[jnp.mod(k - m, ring)], 0.0)

    def body(carry, k):
        z, v_minus, v_plus = carry
        w_minus, w_plus = delayed(v_minus, k), delayed(v_plus, k)
        z_plus = z + jnp.where(k == m, r, 0.0) * loop.jump
        # (u + d)(0-) = 0: the steps start at t = 0
        vm = jnp.where(k == 0, 0.0, row(loop.u_row, z, w_minus) + d)
        u = row(loop.u_row, z_plus, w_plus)
        slot = jnp.mod(k, ring)
        v_minus = v_minus.at[slot].set(vm)
        v_plus = v_plus.at[slot].set(u + d)
        w_end = delayed(v_minus, k + 1)
        y = row(loop.y_row, z_plus, w_plus)
        z_next = phi @ z_plus + gamma_w * w_plus + gamma_s * (w_end - w_plus) / lane.h + gamma_c
        return (jnp.clip(z_next, -STATE_CLIP, STATE_CLIP), v_minus, v_plus), (y, u)

    init = (jnp.zeros(ns), jnp.zeros(ring), jnp.zeros(ring))
    (z_last, _, v_plus), (ys, us) = jax.lax.scan(body, init, jnp.arange(n_steps))
    k_last = jnp.asarray(n_steps)
    w_last = delayed(v_plus, k_last)
    z_last = z_last + jnp.where(k_last == m, r, 0.0) * loop.jump
    y_last = row(loop.y_row, z_last, w_last)
    u_last = row(loop.u_row, z_last, w_last)
    return jnp.concatenate([ys, y_last[None]]), jnp.concatenate([us, u_last[None]])


def plant_zoh(plant: PlantArrays, h, substeps: int):
    """The plant's zero-order-hold matrices over ``j h``, ``j = 0..substeps``:
    ``(phi (substeps+1, n, n), gamma (substeps+1, n))``."""
    n = plant.a.shape[-1]
    augmented = jnp.zeros((n + 1, n + 1)).at[:n, :n].set(plant.a).at[:n, n].set(plant.b)
    transition = expm(augmented * h)
    phi_1, gamma_1 = transition[:n, :n], transition[:n, n]

    def body(carry, _):
        phi, gamma = carry
        return (phi_1 @ phi, phi_1 @ gamma + gamma_1), carry

    _, (phis, gammas) = jax.lax.scan(body, (jnp.eye(n), jnp.zeros(n)), None, length=substeps + 1)
    return phis, gammas


def sampled_response(lane: LaneArrays, gains, exo, n_steps: int, substeps: int, max_delay: int):
    """``(y, u)`` of the sampled loop on the fine grid (``substeps`` grid steps per period).

    ``max_delay`` (static) bounds ``lane.delay_steps`` (the dead time in periods) in the batch.
    ``u`` is the held controller output.
    """
    phis, gammas = plant_zoh(lane.plant, lane.h, substeps)
    law = sampled_law(
        gains, lane.ideal, lane.filtered, lane.tf, lane.period, lane.b, lane.c, xp=jnp
    )
    onehot = jax.nn.one_hot(lane.delay_steps, max_delay + 1, dtype=lane.h.dtype)
    loop = sampled_loop(phis[substeps], gammas[substeps], lane.plant, law, onehot, xp=jnp)
    rows, rows_exo = sampled_outputs(loop, lane.plant, phis[:substeps], gammas[:substeps], xp=jnp)
    n_periods = -(-(n_steps + 1) // substeps)
    starts = _blocked(jnp.zeros(loop.a.shape[0]), loop.a, loop.b @ exo, n_periods)
    y = (starts @ rows.T + rows_exo @ exo).reshape(-1)[: n_steps + 1]
    u = jnp.repeat(starts @ loop.u_row + loop.u_exo @ exo, substeps)[: n_steps + 1]
    return y, u
