"""Batch-last ("lanes") kernel: the closed loop without dead time, fast on a CPU.

XLA's CPU backend multiplies a batch of tiny matrices (``(B, 7, 7) @ (B, 7, 7)``) at about
1-2 GFLOP/s, one small GEMM after another. Written with the batch as the *last* (minor) axis and
the inner ``k`` sum unrolled, the same product is ``n`` fused, vectorised multiply-adds over
``B`` lanes and runs 2-5x faster (``benchmarks/README.md``). Automatic differentiation of that
form is slow on the CPU (reverse mode 25x and forward mode 6-20x the primal, measured), so the
package differentiates this kernel by forward differences (:mod:`sostiae_jax.objective`).

The matrix exponential is a degree-12 Taylor polynomial (Paterson-Stockmeyer, 5 products) after
scaling to ``||X||_1 <= 1/2`` (truncation below 2e-14), followed by per-lane squarings.

:func:`continuous_response_lanes` matches :func:`sostiae_jax.simulate.continuous_response` (the
reference kernel, built on ``jax.scipy.linalg.expm``) to rounding, and
:func:`delay_response_lanes` matches :func:`sostiae_jax.simulate.delay_response` (the loop with
an input dead time); the tests check them against the reference kernels and python-control.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

from .controller import continuous_law
from .loop import continuous_loop, delay_loop
from .simulate import STATE_CLIP, LaneArrays, delay_generator

__all__ = [
    "expm_lanes",
    "default_block",
    "continuous_response_lanes",
    "delay_block",
    "delay_response_lanes",
    "TAYLOR_NORM",
    "MAX_DELAY_BLOCK",
    "IN_LOOP_VALUES",
]

#: Lanes are scaled by 2^-s until their 1-norm is at most this before the Taylor polynomial.
TAYLOR_NORM = 0.5
_INV_FACTORIAL = [1.0 / math.factorial(k) for k in range(13)]


@partial(jax.jit, inline=True)
def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """Lane-wise matrix product ``(m, k, B) x (k, n, B) -> (m, n, B)``."""
    acc = a[:, 0, None, :] * b[None, 0]
    for k in range(1, a.shape[1]):
        acc = acc + a[:, k, None, :] * b[None, k]
    return acc


@partial(jax.jit, inline=True)
def _mv(a: jax.Array, x: jax.Array) -> jax.Array:
    """Lane-wise matrix-vector product ``(m, k, B) x (k, B) -> (m, B)``."""
    acc = a[:, 0] * x[0]
    for k in range(1, a.shape[1]):
        acc = acc + a[:, k] * x[k]
    return acc


def squarings_needed(norm: jax.Array) -> jax.Array:
    """Squarings ``s >= 0`` such that ``norm / 2^s <= TAYLOR_NORM``."""
    ratio = jnp.maximum(norm / TAYLOR_NORM, 1e-300)
    return jnp.maximum(jnp.ceil(jnp.log2(ratio)), 0.0)


def expm_lanes(x: jax.Array, max_squarings: int = 60) -> tuple[jax.Array, jax.Array]:
    """``expm`` of every lane of ``x (m, m, B)``; returns ``(expm(x), ok (B,))``.

    Each lane is scaled by ``2^-s`` to a 1-norm of at most :data:`TAYLOR_NORM`; the squarings
    run in a ``while_loop`` to the largest ``s`` in the batch (so one stiff lane costs the batch
    a few products, not a static worst case). Forward mode only (the package differentiates by
    finite differences). Lanes that would need more than ``max_squarings`` are ``ok = False``.
    """
    m = x.shape[0]
    # materialise the input: XLA would otherwise fuse its construction (the closed loop's
    # matrix from the plant and the gains) into every product and rebuild it per entry (set
    # (a)'s refinement evaluation 5.7-5.8 -> 5.2-5.3 ms, `benchmarks/step_timing.py`)
    x = jax.lax.optimization_barrier(x)
    norm = jnp.max(jnp.sum(jnp.abs(x), axis=0), axis=0)
    needed = squarings_needed(norm)
    ok = jnp.isfinite(norm) & (needed <= max_squarings)
    s = jnp.where(ok, needed, 0.0)
    x = x * jnp.exp2(-s)
    eye = jnp.eye(m, dtype=x.dtype)[:, :, None]
    c = _INV_FACTORIAL
    x2 = _mm(x, x)
    x3 = _mm(x2, x)
    x4 = _mm(x2, x2)
    p0 = eye + x + c[2] * x2 + c[3] * x3
    p1 = c[4] * eye + c[5] * x + c[6] * x2 + c[7] * x3
    p2 = c[8] * eye + c[9] * x + c[10] * x2 + c[11] * x3 + c[12] * x4
    # Horner in x4, p0 + x4 (p1 + x4 p2), as a scan of two steps: written out, XLA fused the
    # inner product into the outer one and recomputed it for every entry (set (b)'s chunk of
    # order-8 plants, 11 x 11 exponentials: a refinement evaluation 10.0 -> 4.8 ms, a polish
    # evaluation 11.7 -> 9.4 ms, `benchmarks/step_timing.py --set b`, 2026-12-15); the same
    # products in the same order, so the results are unchanged
    result, _ = jax.lax.scan(lambda r, p: (p + _mm(x4, r), None), p2, jnp.stack([p1, p0]))

    def body(carry):
        i, r = carry
        return i + 1.0, jnp.where(i < s, _mm(r, r), r)

    _, result = jax.lax.while_loop(lambda c: c[0] < jnp.max(s), body, (0.0, result))
    return result, ok


#: :func:`continuous_response_lanes` computes the responses inside its recursion's loop when
#: they hold at most this many values (samples x outputs x lanes), else after it from the
#: blocks' first states. In the loop, the responses are stored once and every consumer reads
#: them; after it, XLA fuses their computation into each consumer, which is the faster of the
#: two only for large batches with one or two consumers: the objective program on the
#: reporting grid (the ranking of problems with members) and the report's responses
#: (measured, ``benchmarks/README.md``).
IN_LOOP_VALUES = 2**20


def default_block(n_steps: int) -> int:
    """Samples per block of the recursion: short blocks for short grids (measured, see
    ``benchmarks/README.md``)."""
    return 4 if n_steps <= 1024 else 32


@partial(jax.jit, inline=True)
def _augmented(lane: LaneArrays, gains, exo):
    """One lane's ``[[A, B exo], [0, 0]]``, ``x(0+)`` and output rows over ``[x, 1]``."""
    law = continuous_law(gains, lane.ideal, lane.filtered, lane.tf, lane.b, lane.c, xp=jnp)
    loop = continuous_loop(lane.plant, law, xp=jnp)
    ns = loop.a.shape[0]
    m = jnp.zeros((ns + 1, ns + 1)).at[:ns, :ns].set(loop.a).at[:ns, ns].set(loop.b @ exo)
    rows = jnp.stack(
        [
            jnp.concatenate([loop.y_row, (loop.y_exo @ exo)[None]]),
            jnp.concatenate([loop.u_row, (loop.u_exo @ exo)[None]]),
        ]
    )
    return m, loop.jump * exo[0], rows


def continuous_response_lanes(
    lanes: LaneArrays,
    gains: jax.Array,
    exo: jax.Array,
    n_steps: int,
    with_u: bool = False,
    block: int | None = None,
) -> tuple[jax.Array, jax.Array | None, jax.Array]:
    """Responses of ``B`` loops (no dead time) to constant steps, batch last.

    Args:
      lanes: leaves with a leading batch axis ``B`` (as for :func:`jax.vmap`).
      gains: ``(B, 3)`` absolute gains ``[Kp, Ki, Kd]``; exo: ``(B, 2)`` steps ``[r, d]``.
      n_steps: static grid length; outputs are sampled at ``t = 0, h, ..., n_steps h``.
      with_u: (static) also return the controller output ``u``.
      block: samples per block of the recursion (a power of two; default
        :func:`default_block`), as in :func:`sostiae_jax.simulate.continuous_response`.

    Returns ``(y (n_steps+1, B), u (n_steps+1, B) or None, ok (B,))``: the same values whether
    they are computed inside the recursion's loop or after it (:data:`IN_LOOP_VALUES`).
    """
    block = default_block(n_steps) if block is None else block
    m, x0, out = jax.vmap(_augmented, out_axes=-1)(lanes, gains, exo)
    out = out if with_u else out[:1]
    ns = x0.shape[0]
    transition, ok = expm_lanes(m * lanes.h)
    # materialise: XLA's CPU fusion would otherwise recompute the exponential in every consumer
    transition = jax.lax.optimization_barrier(transition)
    ad, bd = transition[:ns, :ns], transition[:ns, ns]
    rows = out[None, :, :ns]  # rows[j] = O Ad^j, (J, outputs, ns, B)
    step_a, step_b = ad, bd
    while rows.shape[0] < block:
        shifted = rows[:, :, 0, None, :] * step_a[None, None, 0]
        for k in range(1, ns):
            shifted = shifted + rows[:, :, k, None, :] * step_a[None, None, k]
        rows = jnp.concatenate([rows, shifted])
        step_b = _mv(step_a, step_b) + step_b
        step_a = _mm(step_a, step_a)
        rows, step_a, step_b = jax.lax.optimization_barrier((rows, step_a, step_b))
    rows = rows[:block]
    per_row = jnp.sum(rows * bd[None, None], axis=2)  # (block, outputs, B): O Ad^j Bd
    constant = jnp.cumsum(per_row, axis=0) - per_row + out[None, :, ns]
    n_blocks = -(-(n_steps + 1) // block)

    def block_values(x):  # (block, outputs, B): the block's outputs from its first state
        values = x[..., None, None, 0, :] * rows[:, :, 0, :]
        for k in range(1, ns):
            values = values + x[..., None, None, k, :] * rows[:, :, k, :]
        return values + constant

    def advance(x):
        return jnp.clip(_mv(step_a, x) + step_b, -STATE_CLIP, STATE_CLIP)

    if n_blocks * block * out.shape[0] * x0.shape[-1] <= IN_LOOP_VALUES:
        # each block's outputs computed in the loop, as its state is reached: a loop's outputs
        # are stored, so the consumers (criterion, model rows, Jacobian) read them instead of
        # each computing them again in its own fusion
        def body(x, _):
            values = block_values(x)
            return advance(x), tuple(values[:, o] for o in range(values.shape[1]))

        _, columns = jax.lax.scan(body, x0, None, length=n_blocks)  # (n_blocks, block, B) each
        y, *u = (c.reshape(n_blocks * block, -1)[: n_steps + 1] for c in columns)
        return y, (u[0] if with_u else None), ok

    def step(x, _):
        return advance(x), x

    _, starts = jax.lax.scan(step, x0, None, length=n_blocks)  # (n_blocks, ns, B)
    values = block_values(starts).reshape(n_blocks * block, out.shape[0], -1)
    # (the program as it was before the loop's variant: in the compiled program, XLA's CPU
    # fusion computes the responses in each consumer all the same)
    values = jax.lax.optimization_barrier(values[: n_steps + 1])
    return values[:, 0], (values[:, 1] if with_u else None), ok


#: Most steps per block of :func:`delay_response_lanes`. Set (b)'s dead-time chunk
#: (``benchmarks/step_timing.py --set b``, 2026-12-15, against the reference kernel): a polish
#: evaluation (16 lanes x 6145 samples, blocks of 8) 13.2 ms against 20.1 ms, a refinement
#: evaluation (3 x 16 lanes x 1281 samples, blocks of 4) 8.1 ms against 10.7 ms; blocks of 16
#: gained nothing more. With the block's steps written out in the loop body instead of an inner
#: scan, XLA fused the steps' chain and recomputed it: blocks of 4 and 8 were slower than the
#: reference kernel.
MAX_DELAY_BLOCK = 8


def delay_block(delay_steps) -> int:
    """Steps per block of :func:`delay_response_lanes` for a batch whose shortest dead time is
    ``min(delay_steps)`` steps: the largest power of two not above it, at most
    :data:`MAX_DELAY_BLOCK`."""
    shortest = max(1, int(min(delay_steps)))
    return min(MAX_DELAY_BLOCK, 1 << (shortest.bit_length() - 1))


@partial(jax.jit, inline=True)
def _delay_parts(lane: LaneArrays, gains, exo):
    """One lane's generator (:func:`sostiae_jax.simulate.delay_generator`), its rows of ``u``
    and ``y`` and the jump of ``z`` at ``t = L`` for the setpoint step ``r``."""
    law = continuous_law(gains, lane.ideal, lane.filtered, lane.tf, lane.b, lane.c, xp=jnp)
    loop = delay_loop(lane.plant, law, xp=jnp)
    return delay_generator(loop, exo[0]), loop.u_row, loop.y_row, loop.jump * exo[0]


def delay_response_lanes(
    lanes: LaneArrays,
    gains: jax.Array,
    exo: jax.Array,
    n_steps: int,
    ring: int,
    block: int,
    with_u: bool = False,
) -> tuple[jax.Array, jax.Array | None, jax.Array]:
    """Responses of ``B`` loops with an input dead time to constant steps, batch last.

    The recursion of :func:`sostiae_jax.simulate.delay_response`, step for step, in blocks of
    ``block`` steps (static, at most the batch's shortest ``delay_steps``: see
    :func:`delay_block`): within a block the plant's delayed input is known from the delay line
    (it left the controller at least ``block`` steps before), so a block reads the delay line
    once, computes the forcing of all its steps at once, runs only ``z[k+1] = phi z[k] +
    forcing[k]`` in sequence (an inner scan), then the outputs of all its steps at once, and
    writes its block of the line once. ``ring`` (static) exceeds the largest ``delay_steps``,
    as there. Returns ``(y (n_steps+1, B), u (n_steps+1, B) or None, ok (B,))``.
    """
    big, u_row, y_row, jump = jax.vmap(_delay_parts, out_axes=-1)(lanes, gains, exo)
    ns = u_row.shape[0] - 2
    transition, ok = expm_lanes(big * lanes.h)
    transition = jax.lax.optimization_barrier(transition)
    phi = transition[:ns, :ns]
    gamma_w, gamma_s, gamma_c = (transition[:ns, ns + i] for i in range(3))
    r, d = exo[:, 0], exo[:, 1]
    delay = lanes.delay_steps.astype(jnp.int32)
    length = -(-ring // block) * block  # a whole number of blocks: a block never wraps
    offsets = jnp.arange(block, dtype=jnp.int32)
    phi_jump = _mv(phi, jump)  # phi z_plus = phi z + phi jump at t = L

    def row(weights, z, w):
        """``weights . [z, w, r]`` for states ``z (..., ns, B)`` and ``w (..., B)``."""
        acc = weights[ns] * w + weights[ns + 1] * r
        for j in range(ns):
            acc = acc + weights[j] * z[..., j, :]
        return acc

    def delayed(line, samples):
        """``line[samples]`` per lane, 0 before the first sample; samples ``(block, B)``."""
        index = jnp.mod(samples, length)
        return jnp.where(samples >= 0, jnp.take_along_axis(line, index, axis=0), 0.0)

    def body(carry, start):
        z, v_minus, v_plus = carry
        k = start + offsets[:, None]  # (block, B)
        w_minus, w_plus = delayed(v_minus, k - delay), delayed(v_plus, k - delay)
        # (u + d)(0-) = 0: the steps start at t = 0
        first = jnp.where(start == 0, 0.0, row(u_row, z, w_minus[0]) + d)
        # the left limit at the end of each step; a dead time of exactly `block` steps reads
        # at the block's last step the sample this block writes first
        end = k + 1 - delay
        w_end = jnp.where(end == start, first[None], delayed(v_minus, end))
        at_delay = jnp.where(k == delay, 1.0, 0.0)[:, None]  # (block, 1, B)
        forcing = (  # everything of z[k+1] but phi z[k], for the block's steps at once
            gamma_w * w_plus[:, None]
            + gamma_s * ((w_end - w_plus) / lanes.h)[:, None]
            + gamma_c
            + at_delay * phi_jump
        )

        def advance(z, force):  # z[k] before the jump: the only sequential part
            return jnp.clip(_mv(phi, z) + force, -STATE_CLIP, STATE_CLIP), z

        z, states = jax.lax.scan(advance, z, forcing)  # states (block, ns, B)
        plus = states + at_delay * jump
        u_block = row(u_row, plus, w_plus)
        lefts = row(u_row, states, w_minus) + d
        lefts = jnp.concatenate([first[None], lefts[1:]])
        slot = (jnp.mod(start, length), jnp.int32(0))
        v_minus = jax.lax.dynamic_update_slice(v_minus, lefts, slot)
        v_plus = jax.lax.dynamic_update_slice(v_plus, u_block + d, slot)
        return (z, v_minus, v_plus), (row(y_row, plus, w_plus), u_block)

    count = gains.shape[0]
    init = (jnp.zeros((ns, count)), jnp.zeros((length, count)), jnp.zeros((length, count)))
    n_blocks = -(-(n_steps + 1) // block)
    starts = jnp.arange(n_blocks, dtype=jnp.int32) * block
    _, (ys, us) = jax.lax.scan(body, init, starts)
    y = ys.reshape(n_blocks * block, count)[: n_steps + 1]
    u = us.reshape(n_blocks * block, count)[: n_steps + 1] if with_u else None
    return y, u, ok
