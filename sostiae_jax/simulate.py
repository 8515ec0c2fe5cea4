"""The array core: closed-loop unit-step responses, differentiable in the gains.

Everything here is pure JAX on fixed shapes (no Python objects, no exceptions) and is meant to be
``vmap``-ped over cases and starts and ``jit``-ted by the caller.

Closed loop without dead time
-----------------------------
States ``x = [xp (n plant states), xi (integral of e), xf (derivative filter)]``, reference
``r = 1`` for ``t > 0``. The controller output is affine in ``[x, 1]``::

    u = (Dc (1 - Cp xp) + Ki xi - (Kd/Tf) xf [PIDF] - Kd Cp Ap xp [PID])
        / (1 + Dc Dp + Kd Cp Bp [PID])

with ``Dc = Kp (+ Kd/Tf for PIDF)``. For a step the closed-loop input is constant, so the zero-order
hold discretisation ``[[Ad, Bd], [0, 1]] = expm([[A, B], [0, 0]] h)`` is exact at the samples: the
grid step only enters the trapezoidal integral. The ideal derivative's impulse at ``t = 0`` enters
as the initial state jump ``xp(0+) = Bp Kd / (1 + Kd Cp Bp)``.

Closed loop with an input dead time ``L = m h``
-----------------------------------------------
The plant sees ``w(t) = u(t - L)``, known from the history. Over one step the loop is open in
``w``, so with ``w`` taken linear between samples (first-order hold; the jumps of ``u`` happen only
at multiples of ``L``, which are samples) one block matrix exponential gives the exact transition
for that input. The error is the interpolation error of the smooth part of ``u``, O(h^2). Left and
right limits of ``u`` are kept at each sample so that jumps are carried exactly.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import expm

__all__ = [
    "LoopArrays",
    "closed_loop_rows",
    "step_response",
    "delay_step_response",
    "STATE_CLIP",
]

#: States are clipped to +-STATE_CLIP so that an unstable trial point never overflows to inf.
STATE_CLIP = 1e12


class LoopArrays(NamedTuple):
    """Arrays that describe one closed loop (a leading batch axis when batched).

    Shapes for one case: ``a (n, n)``, ``b (n,)``, ``c (n,)``; the rest are scalars. Plants of
    lower order are padded with decoupled, unexcited states (``a = -1`` on the diagonal).
    """

    a: jax.Array
    b: jax.Array
    c: jax.Array
    d: jax.Array
    ideal: jax.Array  # 1.0 for ideal PID, else 0.0
    filtered: jax.Array  # 1.0 for PIDF, else 0.0
    tf: jax.Array  # derivative filter time constant (1.0 where unused)
    h: jax.Array  # simulation step, seconds
    delay_steps: jax.Array  # int, dead time in steps (>= 1 for the delay kernel, else 0)


def _controller_terms(loop: LoopArrays, gains: jax.Array):
    kp, ki, kd = gains[0], gains[1], gains[2]
    tf = jnp.where(loop.filtered > 0, loop.tf, 1.0)
    dc = kp + loop.filtered * kd / tf
    return kp, ki, kd, tf, dc


def closed_loop_rows(loop: LoopArrays, gains: jax.Array):
    """Closed loop without dead time for ``gains = [Kp, Ki, Kd]``.

    Returns ``(m, x0, y_row)``: ``m`` is the ``(n+3, n+3)`` augmented matrix ``[[A, B], [0, 0]]``
    of ``x' = A x + B`` (states ``[xp, xi, xf]``), ``x0`` the ``(n+2,)`` state at ``t = 0+`` and
    ``y_row`` the ``(n+3,)`` row with ``y = y_row . [x, 1]``.
    For PI and PID the filter state is decoupled (``xf' = -xf``, never excited).
    """
    n = loop.a.shape[0]
    kp, ki, kd, tf, dc = _controller_terms(loop, gains)
    del kp
    zeros_n = jnp.zeros(n)
    cb = loop.c @ loop.b
    den = 1.0 + dc * loop.d + loop.ideal * kd * cb
    # rows over [xp (n), xi, xf, 1]
    u_row = (
        dc * jnp.concatenate([-loop.c, jnp.array([0.0, 0.0, 1.0])])
        + ki * jnp.concatenate([zeros_n, jnp.array([1.0, 0.0, 0.0])])
        - loop.filtered * (kd / tf) * jnp.concatenate([zeros_n, jnp.array([0.0, 1.0, 0.0])])
        - loop.ideal * kd * jnp.concatenate([loop.c @ loop.a, jnp.zeros(3)])
    ) / den
    y_row = jnp.concatenate([loop.c, jnp.zeros(3)]) + loop.d * u_row
    e_row = jnp.concatenate([zeros_n, jnp.array([0.0, 0.0, 1.0])]) - y_row
    xf_sel = jnp.concatenate([zeros_n, jnp.array([0.0, 1.0, 0.0])])
    plant_rows = jnp.concatenate([loop.a, jnp.zeros((n, 3))], axis=1) + jnp.outer(loop.b, u_row)
    filter_row = jnp.where(loop.filtered > 0, (e_row - xf_sel) / tf, -xf_sel)
    m = jnp.concatenate(
        [plant_rows, e_row[None, :], filter_row[None, :], jnp.zeros((1, n + 3))], axis=0
    )
    x0 = jnp.concatenate([loop.ideal * kd * loop.b / den, jnp.zeros(2)])
    return m, x0, y_row


def _powers(ad: jax.Array, bd: jax.Array, block: int):
    """``ad^j`` and ``sum_{i<j} ad^i bd`` for ``j = 0..block-1`` by doubling (log2(block) steps)."""
    ns = ad.shape[0]
    powers = jnp.eye(ns)[None]
    offsets = jnp.zeros((1, ns))
    step_a, step_b = ad, bd
    while powers.shape[0] < block:
        # x_{j+m} = ad^m x_j + (offset after m steps): append the shifted copy of what we have
        powers = jnp.concatenate([powers, jnp.einsum("ij,kjl->kil", step_a, powers)])
        offsets = jnp.concatenate([offsets, offsets @ step_a.T + step_b])
        step_a, step_b = step_a @ step_a, step_a @ step_b + step_b
    return powers[:block], offsets[:block], step_a, step_b


def step_response(loop: LoopArrays, gains: jax.Array, n_steps: int, block: int = 32) -> jax.Array:
    """Unit-step response ``y`` at ``t = 0, h, ..., n_steps h`` (no dead time), ``(n_steps+1,)``.

    ``y[0]`` is ``y(0+)`` (non-zero for a biproper loop), as in ``control.step_response``.
    The recursion ``x[k+1] = Ad x[k] + Bd`` is run in blocks of ``block`` (a power of two) steps:
    a scan over block starts with ``Ad^block``, then one matrix product gives every sample
    in every block, ``y[b block + j] = C Ad^j x[b block] + C sum_{i<j} Ad^i Bd``. That keeps the
    sequential part ``block`` times shorter, which is what costs on a CPU.
    """
    m, x0, y_row = closed_loop_rows(loop, gains)
    ns = x0.shape[0]
    transition = expm(m * loop.h)
    ad, bd = transition[:ns, :ns], transition[:ns, ns]
    powers, offsets, ad_block, bd_block = _powers(ad, bd, block)
    n_blocks = -(-(n_steps + 1) // block)

    def body(x, _):
        return jnp.clip(ad_block @ x + bd_block, -STATE_CLIP, STATE_CLIP), x

    _, starts = jax.lax.scan(body, x0, None, length=n_blocks)
    c_row = y_row[:ns]
    gains_per_offset = jnp.einsum("i,jik->jk", c_row, powers)  # (block, ns): C Ad^j
    constant = offsets @ c_row + y_row[ns]  # (block,)
    y = starts @ gains_per_offset.T + constant  # (n_blocks, block)
    return y.reshape(-1)[: n_steps + 1]


def _delay_rows(loop: LoopArrays, gains: jax.Array):
    """Open-in-``w`` loop for the delay kernel: ``z' = F z + G w + H``, ``u = U . [z, w, 1]``."""
    n = loop.a.shape[0]
    kp, ki, kd, tf, dc = _controller_terms(loop, gains)
    del kp
    zeros_n = jnp.zeros(n)
    # rows over [xp (n), xi, xf, w, 1]
    y_row = jnp.concatenate([loop.c, jnp.array([0.0, 0.0]), loop.d[None], jnp.array([0.0])])
    one = jnp.concatenate([zeros_n, jnp.array([0.0, 0.0, 0.0, 1.0])])
    e_row = one - y_row
    xf_sel = jnp.concatenate([zeros_n, jnp.array([0.0, 1.0, 0.0, 0.0])])
    xi_sel = jnp.concatenate([zeros_n, jnp.array([1.0, 0.0, 0.0, 0.0])])
    u_row = (
        dc * e_row
        + ki * xi_sel
        - loop.filtered * (kd / tf) * xf_sel
        - loop.ideal * kd * jnp.concatenate([loop.c @ loop.a, jnp.zeros(4)])
    )
    plant_rows = jnp.concatenate(
        [loop.a, jnp.zeros((n, 2)), loop.b[:, None], jnp.zeros((n, 1))], axis=1
    )
    filter_row = jnp.where(loop.filtered > 0, (e_row - xf_sel) / tf, -xf_sel)
    rows = jnp.concatenate([plant_rows, e_row[None, :], filter_row[None, :]], axis=0)
    jump = jnp.concatenate([loop.ideal * kd * loop.b, jnp.zeros(2)])
    return rows, u_row, y_row, jump


def delay_step_response(loop: LoopArrays, gains: jax.Array, n_steps: int, ring: int) -> jax.Array:
    """Unit-step response with the exact input dead time ``loop.delay_steps * loop.h``.

    ``ring`` (static) must exceed the largest ``delay_steps`` in the batch. Returns ``y`` at
    ``t = 0, h, ..., n_steps h`` (right limits), shape ``(n_steps+1,)``.
    """
    rows, u_row, y_row, jump = _delay_rows(loop, gains)
    ns = rows.shape[0]
    # d/dt [z, w, slope, 1] = [[F, G, 0, H], [0, 0, 1, 0], 0, 0]
    big = jnp.zeros((ns + 3, ns + 3))
    big = big.at[:ns, :ns].set(rows[:, :ns])
    big = big.at[:ns, ns].set(rows[:, ns])
    big = big.at[:ns, ns + 2].set(rows[:, ns + 1])
    big = big.at[ns, ns + 1].set(1.0)
    transition = expm(big * loop.h)
    phi = transition[:ns, :ns]
    gamma_w = transition[:ns, ns]
    gamma_s = transition[:ns, ns + 1]
    gamma_c = transition[:ns, ns + 2]
    m = loop.delay_steps

    def u_of(z, w):
        return u_row[:ns] @ z + u_row[ns] * w + u_row[ns + 1]

    def delayed(buffer, k):
        return jnp.where(k - m >= 0, buffer[jnp.mod(k - m, ring)], 0.0)

    def body(carry, k):
        z, u_minus, u_plus = carry
        w_minus, w_plus = delayed(u_minus, k), delayed(u_plus, k)
        z_plus = z + jnp.where(k == m, 1.0, 0.0) * jump
        um = jnp.where(k == 0, 0.0, u_of(z, w_minus))  # u(0-) = 0: the step starts at t = 0
        up = u_of(z_plus, w_plus)
        slot = jnp.mod(k, ring)
        u_minus = u_minus.at[slot].set(um)
        u_plus = u_plus.at[slot].set(up)
        w_end = delayed(u_minus, k + 1)
        y = y_row[:ns] @ z_plus + y_row[ns] * w_plus
        z_next = phi @ z_plus + gamma_w * w_plus + gamma_s * (w_end - w_plus) / loop.h + gamma_c
        return (jnp.clip(z_next, -STATE_CLIP, STATE_CLIP), u_minus, u_plus), y

    init = (jnp.zeros(ns), jnp.zeros(ring), jnp.zeros(ring))
    (z_last, u_minus, u_plus), ys = jax.lax.scan(body, init, jnp.arange(n_steps))
    k_last = jnp.asarray(n_steps)
    w_last = delayed(u_plus, k_last)
    y_last = y_row[:ns] @ (z_last + jnp.where(k_last == m, 1.0, 0.0) * jump) + y_row[ns] * w_last
    return jnp.concatenate([ys, y_last[None]])
