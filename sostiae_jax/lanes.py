"""Batch-last ("lanes") kernels: the closed loop without dead time, fast on a CPU.

XLA's CPU backend multiplies a batch of tiny matrices (``(B, 7, 7) @ (B, 7, 7)``) at about
1-2 GFLOP/s, one small GEMM after another. Written with the batch as the *last* (minor) axis and
the inner ``k`` sum unrolled, the same product is ``n`` fused, vectorised multiply-adds over
``B`` lanes and runs 2-5x faster (``benchmarks/README.md``). Automatic differentiation of that
form is slow on the CPU (reverse mode 25x and forward mode 6-20x the primal, measured), so the
package differentiates these kernels by forward differences: with three gains, four primal
passes in one call.

The matrix exponential is a degree-12 Taylor polynomial (Paterson-Stockmeyer, 5 products) after
scaling to ``||X||_1 <= 1/2`` (truncation below 2e-14), followed by per-lane squarings.

Everything matches :func:`sostiae_jax.simulate.step_response` (the reference kernel, built on
``jax.scipy.linalg.expm``) to rounding; the tests check both against python-control.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .simulate import STATE_CLIP, LoopArrays, closed_loop_rows

__all__ = [
    "mm",
    "mv",
    "expm_lanes",
    "squarings_needed",
    "default_block",
    "step_response_lanes",
    "TAYLOR_NORM",
]

#: Lanes are scaled by 2^-s until their 1-norm is at most this before the Taylor polynomial.
TAYLOR_NORM = 0.5
_INV_FACTORIAL = [1.0 / math.factorial(k) for k in range(13)]


def mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """Lane-wise matrix product ``(m, k, B) x (k, n, B) -> (m, n, B)``."""
    acc = a[:, 0, None, :] * b[None, 0]
    for k in range(1, a.shape[1]):
        acc = acc + a[:, k, None, :] * b[None, k]
    return acc


def mv(a: jax.Array, x: jax.Array) -> jax.Array:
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
    norm = jnp.max(jnp.sum(jnp.abs(x), axis=0), axis=0)
    needed = squarings_needed(norm)
    ok = jnp.isfinite(norm) & (needed <= max_squarings)
    s = jnp.where(ok, needed, 0.0)
    x = x * jnp.exp2(-s)
    eye = jnp.eye(m, dtype=x.dtype)[:, :, None]
    c = _INV_FACTORIAL
    x2 = mm(x, x)
    x3 = mm(x2, x)
    x4 = mm(x2, x2)
    p0 = eye + x + c[2] * x2 + c[3] * x3
    p1 = c[4] * eye + c[5] * x + c[6] * x2 + c[7] * x3
    p2 = c[8] * eye + c[9] * x + c[10] * x2 + c[11] * x3 + c[12] * x4
    result = p0 + mm(x4, p1 + mm(x4, p2))

    def body(carry):
        i, r = carry
        return i + 1.0, jnp.where(i < s, mm(r, r), r)

    _, result = jax.lax.while_loop(lambda c: c[0] < jnp.max(s), body, (0.0, result))
    return result, ok


def default_block(n_steps: int) -> int:
    """Samples per block of the recursion: short blocks for short grids (measured, see
    ``benchmarks/README.md``)."""
    return 4 if n_steps <= 1024 else 32


def step_response_lanes(
    loop: LoopArrays, gains: jax.Array, n_steps: int, block: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """Unit-step responses of ``B`` loops (no dead time), batch last.

    Args:
      loop: leaves with a leading batch axis ``B`` (as for :func:`jax.vmap`).
      gains: ``(B, 3)`` absolute gains ``[Kp, Ki, Kd]``.
      n_steps: static grid length; ``y`` is sampled at ``t = 0, h, ..., n_steps h``.
      block: samples per block of the recursion (a power of two; default
        :func:`default_block`), as in :func:`sostiae_jax.simulate.step_response`.

    Returns ``(y (n_steps+1, B), ok (B,))``.
    """
    block = default_block(n_steps) if block is None else block
    m, x0, y_row = jax.vmap(closed_loop_rows, out_axes=-1)(loop, gains)
    ns = x0.shape[0]
    transition, ok = expm_lanes(m * loop.h)
    # materialise: XLA's CPU fusion would otherwise recompute the exponential in every consumer
    transition = jax.lax.optimization_barrier(transition)
    ad, bd = transition[:ns, :ns], transition[:ns, ns]
    rows = y_row[None, :ns]  # rows[j] = C Ad^j, (J, ns, B)
    step_a, step_b = ad, bd
    while rows.shape[0] < block:
        shifted = rows[:, 0, None, :] * step_a[None, 0]
        for k in range(1, ns):
            shifted = shifted + rows[:, k, None, :] * step_a[None, k]
        rows = jnp.concatenate([rows, shifted])
        step_b = mv(step_a, step_b) + step_b
        step_a = mm(step_a, step_a)
        rows, step_a, step_b = jax.lax.optimization_barrier((rows, step_a, step_b))
    rows = rows[:block]
    per_row = jnp.sum(rows * bd[None], axis=1)  # (block, B): C Ad^j Bd
    constant = jnp.cumsum(per_row, axis=0) - per_row + y_row[ns][None]
    n_blocks = -(-(n_steps + 1) // block)

    def body(x, _):
        return jnp.clip(mv(step_a, x) + step_b, -STATE_CLIP, STATE_CLIP), x

    _, starts = jax.lax.scan(body, x0, None, length=n_blocks)  # (n_blocks, ns, B)
    y = starts[:, None, 0, :] * rows[None, :, 0, :]
    for k in range(1, ns):
        y = y + starts[:, None, k, :] * rows[None, :, k, :]
    y = (y + constant[None]).reshape(n_blocks * block, -1)
    return y[: n_steps + 1], ok
