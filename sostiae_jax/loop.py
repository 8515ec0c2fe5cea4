"""The closed loop: a plant realisation and a controller law (:mod:`sostiae_jax.controller`)
interconnected, for NumPy or ``jax.numpy`` (``xp``), with leading batch axes on every array.

The plant ``xp' = Ap xp + Bp w``, ``y = Cp xp + Dp w`` sees ``w = u + d`` (``d`` a load at its
input), delayed by its dead time ``L`` if it has one. The exogenous inputs are constant steps
``exo = [r, d]`` for ``t > 0``: the setpoint run is ``[1, 0]``, the load run ``[0, 1]``.
Three forms, one per simulator:

- :func:`continuous_loop` (no dead time): ``x' = A x + B exo`` with ``x = [xp, xc]`` and the
  outputs ``y``, ``u`` as rows over ``[x, exo]``. With an ideal derivative the controller's
  ``-Kd y'`` is solved for (``y' = Cp Ap xp + Cp Bp w``) and its impulse ``Kd c r delta(t)``
  enters as the jump ``xp(0+) = Bp Kd c r / (1 + Kd Cp Bp)``.
- :func:`delay_loop` (dead time): the loop open in ``w``: ``z' = F z + G w + H r``,
  ``z = [xp, xc]``, and the rows of ``y`` and ``u`` over ``[z, w, r]``; the simulator keeps
  ``u + d`` in a delay line. The impulse arrives at ``t = L``: ``xp(L+) = xp(L-) + Bp Kd c r``.
- :func:`sampled_loop` (sampled controller of period ``h``, zero-order hold, a dead time of ``m``
  whole samples): the discrete loop ``X[k+1] = A X[k] + B exo`` over ``X = [xp, q, v[k-1], ...,
  v[k-m_pad]]`` (``v = u + d``, the delay line) at the samples, given the plant's ZOH matrices
  over ``h``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .controller import ControllerLaw

__all__ = [
    "PlantArrays",
    "ContinuousLoop",
    "DelayLoop",
    "SampledLoop",
    "continuous_loop",
    "delay_loop",
    "sampled_loop",
    "sampled_outputs",
]


class PlantArrays(NamedTuple):
    """A plant realisation: ``a (..., n, n)``, ``b (..., n)``, ``c (..., n)``, ``d (...)``.

    Lower orders are padded with decoupled, unexcited states (``a = -1`` on the diagonal).
    """

    a: Any
    b: Any
    c: Any
    d: Any


class ContinuousLoop(NamedTuple):
    """``x' = a x + b exo``; ``y = y_row . x + y_exo . exo``, ``u`` likewise; ``x(0+) = jump r``.

    Shapes: ``a (..., ns, ns)``, ``b (..., ns, 2)``, rows ``(..., ns)``, ``*_exo (..., 2)``.
    """

    a: Any
    b: Any
    jump: Any
    y_row: Any
    y_exo: Any
    u_row: Any
    u_exo: Any


class DelayLoop(NamedTuple):
    """``z' = f z + g w + h r``; rows of ``y`` and ``u`` over ``[z, w, r]``; the jump of
    ``z`` at ``t = L`` per unit ``r``."""

    f: Any
    g: Any
    h: Any
    y_row: Any
    u_row: Any
    jump: Any


class SampledLoop(NamedTuple):
    """``X[k+1] = a X[k] + b exo``; ``u[k] = u_row . X[k] + u_exo . exo``; and what
    :func:`sampled_outputs` needs for ``y`` between samples (``w[k] = w_row . X + w_exo . exo``
    is the plant input held over the period)."""

    a: Any
    b: Any
    u_row: Any
    u_exo: Any
    w_row: Any
    w_exo: Any


def _dot(x, y, xp):
    return xp.sum(x * y, axis=-1)


def _mv(a, x, xp):
    return xp.sum(a * x[..., None, :], axis=-1)


def _cat(parts, xp, axis: int = -1):
    """Concatenate along ``axis`` (-1 or -2), broadcasting the leading (batch) axes."""
    tail = -axis
    batch = np.broadcast_shapes(*(p.shape[:-tail] for p in parts))
    return xp.concatenate(
        [xp.broadcast_to(p, batch + p.shape[len(p.shape) - tail :]) for p in parts], axis=axis
    )


def _column(x):
    return x[..., None]


def _plant_feedthrough(plant: PlantArrays, law: ControllerLaw, xp):
    """Terms of ``u`` in ``xp`` and ``w`` shared by the forms: ``u = kx . xp + cc . xc + dr r +
    kw w`` with ``kx = dy Cp - Kd Cp Ap`` and ``kw = dy Dp - Kd Cp Bp`` (``y'`` solved for)."""
    ca = _mv(xp.swapaxes(plant.a, -1, -2), plant.c, xp)  # Cp Ap
    cb = _dot(plant.c, plant.b, xp)
    kx = law.dy[..., None] * plant.c - law.kd_ideal[..., None] * ca
    kw = law.dy * plant.d - law.kd_ideal * cb
    return kx, kw, cb


def continuous_loop(plant: PlantArrays, law: ControllerLaw, xp=np) -> ContinuousLoop:
    """The closed loop without dead time (see the module docstring)."""
    kx, kw, cb = _plant_feedthrough(plant, law, xp)
    n = plant.a.shape[-1]
    m = law.a.shape[-1]
    zeros = xp.zeros_like(plant.d)
    # u (1 - kw) = kx xp + cc xc + dr r + kw d   (w = u + d)
    den = 1.0 - kw
    u_row = _cat([kx, law.cc], xp) / den[..., None]
    u_exo = xp.stack([law.dr, kw], axis=-1) / den[..., None]
    w_row, w_exo = u_row, u_exo + xp.stack([zeros, zeros + 1.0], axis=-1)
    y_row = _cat([plant.c, xp.zeros_like(law.cc)], xp) + plant.d[..., None] * w_row
    y_exo = plant.d[..., None] * w_exo
    plant_rows = _cat([plant.a, xp.zeros(plant.a.shape[:-1] + (m,), plant.a.dtype)], xp)
    plant_rows = plant_rows + plant.b[..., None] * w_row[..., None, :]
    law_rows = _cat([xp.zeros(law.a.shape[:-1] + (n,), law.a.dtype), law.a], xp)
    law_rows = law_rows + law.by[..., None] * y_row[..., None, :]
    a = _cat([plant_rows, law_rows], xp, axis=-2)
    b_plant = plant.b[..., None] * w_exo[..., None, :]
    b_law = law.by[..., None] * y_exo[..., None, :]
    b_law = b_law + xp.stack([law.br, xp.zeros_like(law.br)], axis=-1)
    b = _cat([b_plant, b_law], xp, axis=-2)
    impulse = law.kd_ideal * law.c / (1.0 + law.kd_ideal * cb)
    jump = _cat([plant.b * impulse[..., None], xp.zeros_like(law.cc)], xp)
    return ContinuousLoop(a, b, jump, y_row, y_exo, u_row, u_exo)


def delay_loop(plant: PlantArrays, law: ControllerLaw, xp=np) -> DelayLoop:
    """The loop open in the delayed plant input ``w`` (see the module docstring)."""
    kx, kw, _ = _plant_feedthrough(plant, law, xp)
    n = plant.a.shape[-1]
    m = law.a.shape[-1]
    plant_rows = _cat([plant.a, xp.zeros(plant.a.shape[:-1] + (m,), plant.a.dtype)], xp)
    law_rows = _cat([law.by[..., None] * plant.c[..., None, :], law.a], xp)
    f = _cat([plant_rows, law_rows], xp, axis=-2)
    g = _cat([plant.b, law.by * plant.d[..., None]], xp)
    h = _cat([xp.zeros_like(plant.b), law.br], xp)
    y_row = _cat(
        [plant.c, xp.zeros_like(law.cc), plant.d[..., None], xp.zeros_like(_column(kw))], xp
    )
    u_row = _cat([kx, law.cc, _column(kw), _column(law.dr)], xp)
    jump = _cat([plant.b * (law.kd_ideal * law.c)[..., None], xp.zeros_like(law.cc)], xp)
    del n
    return DelayLoop(f, g, h, y_row, u_row, jump)


def sampled_loop(
    phi, gamma, plant: PlantArrays, law: ControllerLaw, delay_onehot, xp=np
) -> SampledLoop:
    """The sampled loop at the controller's samples (see the module docstring).

    ``phi (..., n, n)`` and ``gamma (..., n)`` are the plant's zero-order-hold matrices over one
    period; ``delay_onehot (..., m_pad + 1)`` selects the dead time in samples (entry 0: none).
    Without a dead time, a biproper plant's algebraic loop ``y[k] = Cp xp + Dp (u[k] + d)`` is
    solved for ``u[k]``.
    """
    n = plant.a.shape[-1]
    m_ctrl = law.a.shape[-1]
    m_pad = delay_onehot.shape[-1] - 1
    zeros = xp.zeros_like(plant.d)
    no_delay = delay_onehot[..., 0]
    # u[k] = (cc q + dr r + dy (Cp xp + Dp w[k])) / den, w[k] = (u + d)[k-m]; den = 1 if m > 0
    den = 1.0 - no_delay * law.dy * plant.d
    lag = delay_onehot[..., 1:]  # weights over [u[k-1], ..., u[k-m_pad]]
    w_row = _cat([xp.zeros_like(plant.c), xp.zeros_like(law.cc), lag], xp)
    u_row = (
        _cat([law.dy[..., None] * plant.c, law.cc, (law.dy * plant.d)[..., None] * lag], xp)
        / den[..., None]
    )
    u_exo = xp.stack([law.dr, no_delay * law.dy * plant.d], axis=-1) / den[..., None]
    # the plant input u + d: applied now without a dead time, else fed to the delay line;
    # w[k] = (u + d)[k - m], the load entering before the dead time as in the continuous loop
    v_exo = u_exo + xp.stack([zeros, zeros + 1.0], axis=-1)
    w_row = w_row + no_delay[..., None] * u_row
    w_exo = no_delay[..., None] * v_exo
    y_row = (
        _cat([plant.c, xp.zeros_like(law.cc), xp.zeros_like(lag)], xp) + plant.d[..., None] * w_row
    )
    y_exo = plant.d[..., None] * w_exo
    plant_rows = _cat([phi, xp.zeros(phi.shape[:-1] + (m_ctrl + m_pad,), phi.dtype)], xp)
    plant_rows = plant_rows + gamma[..., None] * w_row[..., None, :]
    law_rows = _cat(
        [
            xp.zeros(law.a.shape[:-1] + (n,), law.a.dtype),
            law.a,
            xp.zeros(law.a.shape[:-1] + (m_pad,), law.a.dtype),
        ],
        xp,
    )
    law_rows = law_rows + law.by[..., None] * y_row[..., None, :]
    # the delay line shifts: u[k] enters first, the rest move one place on
    eye = xp.eye(m_pad, dtype=phi.dtype) if m_pad else xp.zeros((0, 0), phi.dtype)
    shift = xp.zeros(phi.shape[:-2] + (m_pad, n + m_ctrl + m_pad), phi.dtype)
    if m_pad:
        shift = shift + _cat(
            [
                xp.zeros(phi.shape[:-2] + (m_pad, n + m_ctrl), phi.dtype),
                xp.concatenate([xp.zeros((1, m_pad), phi.dtype), eye[:-1]], axis=0)
                + xp.zeros(phi.shape[:-2] + (m_pad, m_pad), phi.dtype),
            ],
            xp,
        )
        first = xp.concatenate(
            [
                u_row[..., None, :],
                xp.zeros(u_row.shape[:-1] + (m_pad - 1, u_row.shape[-1]), phi.dtype),
            ],
            axis=-2,
        )
        shift = shift + first
    a = _cat([plant_rows, law_rows, shift], xp, axis=-2)
    b_plant = gamma[..., None] * w_exo[..., None, :]
    b_law = law.by[..., None] * y_exo[..., None, :] + xp.stack(
        [law.br, xp.zeros_like(law.br)], axis=-1
    )
    b_shift = xp.zeros(phi.shape[:-2] + (m_pad, 2), phi.dtype)
    if m_pad:
        b_shift = b_shift + xp.concatenate(
            [v_exo[..., None, :], xp.zeros(v_exo.shape[:-1] + (m_pad - 1, 2), phi.dtype)], axis=-2
        )
    b = _cat([b_plant, b_law, b_shift], xp, axis=-2)
    return SampledLoop(a, b, u_row, u_exo, w_row, w_exo)


def sampled_outputs(loop: SampledLoop, plant: PlantArrays, phi_j, gamma_j, xp=np):
    """Rows of ``y`` at ``j dt`` after a sample, over ``[X, exo]``: ``Cp (phi_j xp + gamma_j w) +
    Dp w`` with ``w`` held. ``phi_j (..., J, n, n)`` and ``gamma_j (..., J, n)`` are the plant's
    ZOH matrices over ``j dt``; returns ``(rows (..., J, NX), exo (..., J, 2))``."""
    n = plant.a.shape[-1]
    cphi = xp.sum(plant.c[..., None, :, None] * phi_j, axis=-2)  # (..., J, n): Cp phi_j
    cgamma = xp.sum(plant.c[..., None, :] * gamma_j, axis=-1) + plant.d[..., None]  # (..., J)
    state_part = xp.zeros(cphi.shape[:-1] + (loop.a.shape[-1] - n,), cphi.dtype)
    rows = _cat([cphi, state_part], xp) + cgamma[..., None] * loop.w_row[..., None, :]
    exo = cgamma[..., None] * loop.w_exo[..., None, :]
    return rows, exo
