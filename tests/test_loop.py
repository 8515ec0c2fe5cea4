"""The closed-loop matrices in the frequency domain, against python-control's transfer functions.

The time-domain tests (test_simulate, test_lanes) cover the loops through the kernels; here the
matrices themselves are checked (NumPy, batched over a leading axis, no JAX compile), which
reaches what the RK4 oracle cannot: the exact-delay loop with PIDF, biproper and
relative-degree-1 plants and 2-DOF weights, at ``s`` with ``e^{-sL}`` exact. Expected values are
``F G e/(1 + C G e)`` and friends with C, F from :mod:`reference` (or the backward-Euler law and
``control.c2d`` for the sampled loop), evaluated by python-control.
"""

import control
import numpy as np
import pytest
import scipy.linalg
from reference import controller, reference_part, sampled_controller
from test_controller import _sampled_reference, _tf

import sostiae_jax  # noqa: F401
from sostiae_jax.controller import continuous_law, sampled_law, structure_flags
from sostiae_jax.loop import PlantArrays, continuous_loop, delay_loop, sampled_loop, sampled_outputs
from sostiae_jax.plant import as_plant

ORDER = 4
S_POINTS = np.array([0.01j, 0.3j, 1.0j, 2.5j, 9.0j, 0.4 + 0.7j])

#: (num, den, structure, gains, Tf, b, c, dead time)
CASES = [
    ([1], [1, 3, 3, 1], "PID", (2.8653, 1.1718, 2.6221), 0.0, 1.0, 1.0, 0.5),
    ([1], [1, 2, 1], "PID", (1.0, 0.6, 0.5), 0.0, 0.5, 0.5, 0.3),
    ([1], [1, 1], "PID", (0.8218, 1.3517, 0.3), 0.0, 1.0, 1.0, 0.0),  # no delay: rel. degree 1
    ([1], [1, 1], "PI", (0.5, 0.5, 0.0), 0.0, 0.5, 1.0, 1.0),
    ([1, 0.5], [1, 1], "PIDF", (1.0, 1.0, 0.3), 0.1, 0.5, 0.0, 0.2),  # biproper
    ([1], [1, 1, 0], "PIDF", (0.5, 0.05, 0.8), 0.2, 1.0, 0.5, 0.4),  # integrator
    ([-0.5, 1], [1, 3, 3, 1], "PIDF", (0.4, 0.3, 0.2), 0.5, 0.0, 1.0, 0.7),  # NMP
    ([1], [1, 1, -2], "PIDF", (4.0, 1.0, 2.0), 0.05, 1.0, 0.0, 0.05),  # unstable plant
    ([2, 1], [1, 0.2, 1], "PIDF", (0.3, 0.2, 0.1), 0.3, 0.5, 0.5, 0.25),  # lightly damped
]


def _batch():
    """Plants padded to one order and the laws, stacked on a leading axis."""
    plants = [as_plant((num, den)) for num, den, *_ in CASES]
    a = np.stack([-np.eye(ORDER)] * len(plants))
    b, c = np.zeros((len(plants), ORDER)), np.zeros((len(plants), ORDER))
    for i, p in enumerate(plants):
        k = p.order
        a[i, :k, :k], b[i, :k], c[i, :k] = p.a, p.b, p.c
    plant = PlantArrays(a, b, c, np.array([p.d for p in plants]))
    flags = np.array([structure_flags(case[2]) for case in CASES])
    gains = np.array([case[3] for case in CASES], dtype=float)
    tf = np.array([case[4] or 1.0 for case in CASES])
    weights = np.array([case[5:7] for case in CASES])
    return plant, flags, gains, tf, weights


def _expected(case, s, exp_delay):
    """(r->y, r->u, d->y, d->u) at s, the load before the delay (exact e^{-sL})."""
    num, den, structure, gains, tf, b, c, _ = case
    g = control.tf(num, den)(s) * exp_delay
    feedback = _tf(controller(*gains, structure, tf))(s)
    reference = _tf(reference_part(*gains, structure, tf, b, c))(s)
    closed = 1.0 / (1.0 + feedback * g)
    return reference * g * closed, reference * closed, g * closed, -feedback * g * closed


def _impulse(case):
    """The ideal derivative's impulse in r -> u (left out of the simulated u): k s."""
    num, den, structure, (_, _, kd), _, _, c, delay = case
    if structure != "PID":
        return 0.0
    cb = num[0] / den[0] if len(den) - len(num) == 1 else 0.0
    return c * kd / (1.0 + kd * cb) if not delay else c * kd


def test_continuous_loop_transfer_functions():
    plant, flags, gains, tf, weights = _batch()
    law = continuous_law(gains, flags[:, 0], flags[:, 1], tf, weights[:, 0], weights[:, 1])
    loop = continuous_loop(plant, law)
    assert loop.a.shape == (len(CASES), ORDER + 2, ORDER + 2)
    for i, case in enumerate(CASES):
        eye = np.eye(loop.a.shape[-1])
        for s in S_POINTS:
            resolvent = np.linalg.solve(
                s * eye - loop.a[i], loop.b[i] + np.outer(loop.jump[i], [s, 0])
            )
            y = loop.y_row[i] @ resolvent + loop.y_exo[i]
            u = loop.u_row[i] @ resolvent + loop.u_exo[i]
            ry, ru, dy, du = _expected(case, s, 1.0)
            np.testing.assert_allclose(
                [y[0], u[0] + _impulse(case) * s, y[1], u[1]],
                [ry, ru, dy, du],
                rtol=1e-10,
                atol=1e-12,
            )


def test_delay_loop_transfer_functions_with_the_exact_delay():
    plant, flags, gains, tf, weights = _batch()
    law = continuous_law(gains, flags[:, 0], flags[:, 1], tf, weights[:, 0], weights[:, 1])
    loop = delay_loop(plant, law)
    ns = loop.f.shape[-1]
    for i, case in enumerate(CASES):
        delay = case[-1]
        if not delay:
            continue
        for s in S_POINTS:
            e = np.exp(-s * delay)
            m = np.linalg.inv(s * np.eye(ns) - loop.f[i])
            uz, uw, ur = loop.u_row[i][:ns], loop.u_row[i][ns], loop.u_row[i][ns + 1]
            yz, yw = loop.y_row[i][:ns], loop.y_row[i][ns]
            got = []
            for r, d in ((1.0, 0.0), (0.0, 1.0)):
                # z = M (g w + h r + s jump e r), u = uz z + uw w + ur r, w = e (u + d)
                forced = m @ (loop.h[i] * r + s * loop.jump[i] * e * r)
                w = e * (uz @ forced + ur * r + d) / (1.0 - e * (uz @ m @ loop.g[i] + uw))
                z = forced + m @ loop.g[i] * w
                got += [yz @ z + yw * w, uz @ z + uw * w + ur * r]
            got[1] += _impulse(case) * s
            ry, ru, dy, du = _expected(case, s, e)
            np.testing.assert_allclose(got, [ry, ru, dy, du], rtol=1e-10, atol=1e-12)


H = 0.1
Z_POINTS = np.exp(1j * np.array([0.01, 0.3, 1.0, 2.0, 3.0])) * np.array([1, 1, 1, 1.1, 0.9])


def _zoh(plant, h):
    n = plant.a.shape[-1]
    big = np.zeros(plant.a.shape[:-2] + (n + 1, n + 1))
    big[..., :n, :n], big[..., :n, n] = plant.a, plant.b
    t = np.stack([scipy.linalg.expm(m * h) for m in big])
    return t[:, :n, :n], t[:, :n, n]


@pytest.mark.parametrize("max_delay", [0, 12])
def test_sampled_loop_transfer_functions(max_delay):
    plant, flags, gains, tf, weights = _batch()
    law = sampled_law(gains, flags[:, 0], flags[:, 1], tf, H, weights[:, 0], weights[:, 1])
    phi, gamma = _zoh(plant, H)
    periods = [int(round(case[-1] / H)) if max_delay else 0 for case in CASES]
    onehot = np.eye(max_delay + 1)[periods]
    loop = sampled_loop(phi, gamma, plant, law, onehot)
    rows, rows_exo = sampled_outputs(
        loop,
        plant,
        np.eye(ORDER)[None, None].repeat(len(CASES), 0),
        np.zeros((len(CASES), 1, ORDER)),
    )
    for i, case in enumerate(CASES):
        num, den, structure, g, tf_i, b, c, _ = case
        plant_z = control.c2d(control.tf(num, den), H, "zoh")
        for z in Z_POINTS:
            resolvent = np.linalg.solve(z * np.eye(loop.a.shape[-1]) - loop.a[i], loop.b[i])
            y = rows[i, 0] @ resolvent + rows_exo[i, 0]
            u = loop.u_row[i] @ resolvent + loop.u_exo[i]
            gz = plant_z(z) * z ** -periods[i]
            cz = _tf(sampled_controller(*g, structure, tf_i, H))(z)
            fz = _tf(_sampled_reference(*g, structure, tf_i, H, b, c))(z)
            closed = 1.0 / (1.0 + cz * gz)
            # the load enters before the dead time, as in the continuous loop:
            # d -> y is G_zoh z^-m / (1 + C G_zoh z^-m)
            expected = [fz * gz * closed, fz * closed, gz * closed, -cz * gz * closed]
            np.testing.assert_allclose([y[0], u[0], y[1], u[1]], expected, rtol=1e-9, atol=1e-12)
