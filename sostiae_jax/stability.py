"""Closed-loop poles on the host (NumPy), batched: the eigenvalue check of the selection.

The loop matrices come from :mod:`sostiae_jax.loop` and :mod:`sostiae_jax.controller` (the same
law as the simulators, here with ``xp=numpy``), so the check works on every backend. A
continuous loop is stable when every pole has ``Re < 0``; its dead time enters as its Pade(8)
stand-in (the reported ``stable`` flag of a dead-time loop is then decided on the exact delay by
the Nyquist test of :mod:`sostiae_jax.frequency`). A sampled loop is stable when every
eigenvalue of the discrete loop (the dead time as a delay line of whole samples) has ``|z| < 1``.

Controller states that the gains leave out (the integrator with ``Ki = 0``, the derivative
filter of PI and PID) are decoupled modes at rest, not poles of the loop: they are moved to a
stable place before the eigenvalues are taken, and left out of :func:`loop_poles` (as is the
filter of a PIDF with ``Kd = 0``, at ``-1/Tf``, which ``u`` does not see).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .controller import continuous_law, sampled_law, structure_flags
from .loop import PlantArrays, continuous_loop, sampled_loop

__all__ = ["LoopBatch", "loop_batch", "stability_margin", "loop_poles", "lanes_poles"]


@dataclass
class LoopBatch:
    """Host arrays of ``L`` loops (the lanes of a group) for eigenvalue checks."""

    plant: PlantArrays
    ideal: np.ndarray
    filtered: np.ndarray
    tf: np.ndarray
    b: np.ndarray
    c: np.ndarray
    sampled: bool
    period: np.ndarray
    phi: np.ndarray | None
    gamma: np.ndarray | None
    delay_onehot: np.ndarray | None
    orders: np.ndarray


def loop_batch(members) -> LoopBatch:
    """Build the host arrays from :class:`~sostiae_jax.batching.Member` objects (one kind)."""
    cases = [m.case for m in members]
    sampled = members[0].kind == "sampled"
    realisations = (
        [(c.plant.a, c.plant.b, c.plant.c, c.plant.d) for c in cases]
        if sampled
        else [m.stand_in for m in members]
    )
    n = max(1, max(r[0].shape[0] for r in realisations))
    a = np.stack([-np.eye(n)] * len(cases))
    b, c, d = np.zeros((len(cases), n)), np.zeros((len(cases), n)), np.zeros(len(cases))
    for i, (ra, rb, rc, rd) in enumerate(realisations):
        k = ra.shape[0]
        a[i, :k, :k], b[i, :k], c[i, :k], d[i] = ra, rb, rc, rd
    flags = np.array([structure_flags(case.structure) for case in cases])
    phi = gamma = onehot = None
    if sampled:
        phi = np.zeros((len(cases), n, n))
        gamma = np.zeros((len(cases), n))
        periods = [int(round(case.plant.delay / case.sample_time)) for case in cases]
        onehot = np.zeros((len(cases), max(periods) + 1))
        for i, case in enumerate(cases):
            k = case.plant.order
            phi_i, gamma_i = case.plant.zoh(case.sample_time)
            phi[i] = np.exp(-case.sample_time) * np.eye(n)
            phi[i, :k, :k], gamma[i, :k] = phi_i, gamma_i
            onehot[i, periods[i]] = 1.0
    return LoopBatch(
        plant=PlantArrays(a, b, c, d),
        ideal=flags[:, 0],
        filtered=flags[:, 1],
        tf=np.array([case.tf if case.tf else 1.0 for case in cases]),
        b=np.array([case.setpoint_weight for case in cases]),
        c=np.array([case.derivative_weight for case in cases]),
        sampled=sampled,
        period=np.array([case.sample_time or 0.0 for case in cases]),
        phi=phi,
        gamma=gamma,
        delay_onehot=onehot,
        orders=np.array([r[0].shape[0] for r in realisations]),
    )


def _matrices(batch: LoopBatch, gains: np.ndarray) -> np.ndarray:
    """Loop matrices for gains ``(L, C, 3)`` -> ``(L, C, ns, ns)``, unused modes parked."""

    def per_lane(x):
        return x[:, None]

    plant = PlantArrays(*(per_lane(x) for x in batch.plant))
    n = batch.plant.a.shape[-1]
    ki = gains[..., 1]
    if batch.sampled:
        law = sampled_law(
            gains,
            per_lane(batch.ideal),
            per_lane(batch.filtered),
            per_lane(batch.tf),
            per_lane(batch.period),
            per_lane(batch.b),
            per_lane(batch.c),
        )
        assert batch.phi is not None and batch.gamma is not None and batch.delay_onehot is not None
        loop = sampled_loop(
            batch.phi[:, None], batch.gamma[:, None], plant, law, batch.delay_onehot[:, None]
        )
        a = np.array(loop.a)
        a[..., n, :] = np.where(ki[..., None] == 0.0, 0.0, a[..., n, :])  # I stays 0
        return a
    law = continuous_law(
        gains,
        per_lane(batch.ideal),
        per_lane(batch.filtered),
        per_lane(batch.tf),
        per_lane(batch.b),
        per_lane(batch.c),
    )
    a = np.array(continuous_loop(plant, law).a)
    a[..., n, n] = np.where(ki == 0.0, -1.0, a[..., n, n])  # the unused integrator
    return a


def stability_margin(batch: LoopBatch, gains: np.ndarray) -> np.ndarray:
    """``(L, C)`` for gains ``(L, C, 3)``: the largest pole real part (continuous) or the largest
    ``|z| - 1`` (sampled). The loop is stable where this is ``< 0``."""
    eig = np.linalg.eigvals(_matrices(batch, gains))
    if batch.sampled:
        return np.max(np.abs(eig), axis=-1) - 1.0
    return np.max(eig.real, axis=-1)


def loop_poles(batch: LoopBatch, gains: np.ndarray, lane: int) -> np.ndarray:
    """The closed-loop poles of one lane (``z``-plane for a sampled loop) without the padding
    and the controller's unused modes."""
    return lanes_poles(_slice(batch, lane), np.asarray(gains)[None])[0]


def _kept_modes(batch: LoopBatch, gains: np.ndarray, lane: int) -> tuple[int, ...]:
    """The states of lane ``lane``'s loop matrix that are its own modes at ``gains (3,)``."""
    n_pad = batch.plant.a.shape[-1]
    _, ki, kd = gains
    keep = list(range(int(batch.orders[lane])))
    if ki != 0.0:
        keep.append(n_pad)
    if batch.sampled:
        if kd != 0.0 and batch.ideal[lane] + batch.filtered[lane] > 0:
            keep.append(n_pad + 1)
        assert batch.delay_onehot is not None
        periods = int(np.argmax(batch.delay_onehot[lane]))
        keep += list(range(n_pad + 2, n_pad + 2 + periods))
    elif kd != 0.0 and batch.filtered[lane] > 0:
        keep.append(n_pad + 1)
    return tuple(keep)


def lanes_poles(batch: LoopBatch, gains: np.ndarray) -> list[np.ndarray]:
    """:func:`loop_poles` of every lane at its gains ``(L, 3)``: the loop matrices built at
    once, the eigenvalues taken for lanes with the same modes together."""
    matrices = _matrices(batch, gains[:, None])[:, 0]
    keeps = [_kept_modes(batch, gains[lane], lane) for lane in range(gains.shape[0])]
    poles: list[np.ndarray] = [np.empty(0, complex)] * len(keeps)
    for keep in set(keeps):
        lanes = np.array([lane for lane, k in enumerate(keeps) if k == keep])
        index = np.array(keep)
        values = np.linalg.eigvals(matrices[np.ix_(lanes, index, index)])
        for lane, value in zip(lanes, values, strict=True):
            poles[lane] = value
    return poles


def _slice(batch: LoopBatch, lane: int) -> LoopBatch:
    def pick(x):
        return None if x is None else x[lane : lane + 1]

    return LoopBatch(
        plant=PlantArrays(*(pick(x) for x in batch.plant)),
        ideal=pick(batch.ideal),
        filtered=pick(batch.filtered),
        tf=pick(batch.tf),
        b=pick(batch.b),
        c=pick(batch.c),
        sampled=batch.sampled,
        period=pick(batch.period),
        phi=pick(batch.phi),
        gamma=pick(batch.gamma),
        delay_onehot=pick(batch.delay_onehot),
        orders=pick(batch.orders),
    )
