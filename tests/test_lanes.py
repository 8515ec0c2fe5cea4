"""The batch-last kernel against SciPy's expm and python-control's step responses."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from reference import lane, stack
from test_simulate import (
    CONTINUOUS,
    DIVERGING,
    N_STEPS,
    RUNS,
    continuous_lanes,
    expected_continuous,
)

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import lanes, simulate

_expm = jax.jit(lanes.expm_lanes, static_argnames="max_squarings")


def _random_lanes(norm, count=6, m=7, seed=1):
    rng = np.random.default_rng(seed)
    mats = rng.normal(size=(count, m, m))
    mats *= norm / np.abs(mats).sum(axis=1).max(axis=1)[:, None, None]
    mats[:, 0, 0] -= norm  # keep the exponentials of moderate size
    return mats


@pytest.mark.parametrize("norm", [1e-3, 0.3, 0.5, 5.0, 40.0, 300.0])
def test_expm_lanes_matches_scipy(norm):
    mats = _random_lanes(norm)
    got, ok = _expm(jnp.asarray(np.moveaxis(mats, 0, -1)))
    got = np.moveaxis(np.asarray(got), -1, 0)
    expected = np.stack([scipy.linalg.expm(m) for m in mats])
    assert np.all(np.asarray(ok))
    scale = np.abs(expected).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(got - expected) / scale) < 1e-11


def test_expm_lanes_of_mixed_norms_in_one_batch():
    """Each lane takes its own number of squarings: a stiff lane leaves the others exact."""
    mats = np.concatenate([_random_lanes(n, count=1, seed=i) for i, n in enumerate([1e-3, 3, 300])])
    mats = np.concatenate([mats, np.zeros((3, 7, 7))])  # and three zero lanes: expm = I
    got, ok = _expm(jnp.asarray(np.moveaxis(mats, 0, -1)))
    got = np.moveaxis(np.asarray(got), -1, 0)
    expected = np.stack([scipy.linalg.expm(m) for m in mats])
    assert np.all(np.asarray(ok))
    scale = np.abs(expected).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(got - expected) / scale) < 1e-11


def test_expm_lanes_flags_non_finite_and_too_stiff_lanes():
    mats = np.zeros((2, 2, 4))
    mats[..., 1] = np.nan
    mats[0, 1, 2] = np.inf
    mats[..., 3] = [[-1e30, 0.0], [0.0, -1.0]]  # would need about 101 squarings
    got, ok = _expm(jnp.asarray(mats))
    assert list(np.asarray(ok)) == [True, False, False, False]
    np.testing.assert_allclose(np.asarray(got)[..., 0], np.eye(2), atol=0)
    _, ok = _expm(jnp.asarray(mats[..., 3:]), max_squarings=120)
    assert bool(np.asarray(ok)[0])


def test_squarings_needed_brings_the_norm_under_the_taylor_bound():
    norms = np.array([0.0, 1e-3, 0.5, 0.51, 1.0, 300.0, 1e6])
    s = np.asarray(lanes.squarings_needed(jnp.asarray(norms)))
    assert np.all(norms / 2**s <= lanes.TAYLOR_NORM)
    assert np.all((s == 0) | (norms / 2 ** (s - 1) > lanes.TAYLOR_NORM))


@pytest.fixture(scope="module")
def batch():
    """Every continuous case of test_simulate in both runs, one diverging lane and one lane of
    NaN gains, padded to one plant order."""
    cases = [case[1:] for case in CONTINUOUS] + [DIVERGING, CONTINUOUS[0][1:]]
    loop_lanes, gains = continuous_lanes(cases)
    gains[-1] = np.nan
    count = len(cases)
    exo = np.array([RUNS["setpoint"]] * count + [RUNS["load"]] * count)
    return stack(loop_lanes + loop_lanes), np.concatenate([gains, gains]), exo


@functools.cache
def _kernel(block, with_u=True):
    return jax.jit(
        functools.partial(
            lanes.continuous_response_lanes, n_steps=N_STEPS, with_u=with_u, block=block
        )
    )


@pytest.mark.parametrize("block", [4, 32])
def test_continuous_response_lanes_matches_python_control(batch, block):
    arrays, gains, exo = batch
    y, u, ok = (np.asarray(x) for x in _kernel(block)(arrays, jnp.asarray(gains), exo))
    count = len(CONTINUOUS) + 2
    assert y.shape == u.shape == (N_STEPS + 1, 2 * count)
    ok = ok.reshape(2, count)
    assert np.all(ok[:, :-1]) and not np.any(ok[:, -1])  # the NaN lane, in both runs
    for offset, run in enumerate(RUNS):
        for k, case in enumerate(CONTINUOUS):
            lane_index = offset * count + k
            y_expected, u_expected = expected_continuous(*case[1:], run)
            np.testing.assert_allclose(y[:, lane_index], y_expected, atol=1e-9, err_msg=case[0])
            np.testing.assert_allclose(u[:, lane_index], u_expected, atol=1e-9, err_msg=case[0])
        diverging = offset * count + count - 2
        assert np.all(np.isfinite(y[:, diverging])) and np.max(np.abs(y[:, diverging])) > 1e6


def test_y_alone_without_u_matches_python_control(batch):
    arrays, gains, exo = batch
    y, none, ok = _kernel(32, False)(arrays, jnp.asarray(gains), exo)
    assert none is None
    for k, case in enumerate(CONTINUOUS):
        y_expected, _ = expected_continuous(*case[1:], "setpoint")
        np.testing.assert_allclose(np.asarray(y)[:, k], y_expected, atol=1e-9, err_msg=case[0])


@pytest.mark.parametrize("with_u", [True, False])
def test_responses_in_the_loop_and_after_it_are_the_same(batch, monkeypatch, with_u):
    # lanes.IN_LOOP_VALUES picks where the responses are computed (read while tracing): the
    # same products in the same order either way, so every value is bit-identical
    arrays, gains, exo = batch

    def run():
        kernel = functools.partial(
            lanes.continuous_response_lanes, n_steps=N_STEPS, with_u=with_u, block=32
        )
        outputs = jax.jit(kernel)(arrays, jnp.asarray(gains), exo)
        return [np.asarray(x) for x in outputs if x is not None]

    monkeypatch.setattr(lanes, "IN_LOOP_VALUES", 2**62)
    inside = run()
    monkeypatch.setattr(lanes, "IN_LOOP_VALUES", 0)
    after = run()
    assert len(inside) == len(after) == (3 if with_u else 2)
    for got, expected in zip(inside, after, strict=True):
        np.testing.assert_array_equal(got, expected)


def test_default_block():
    assert lanes.default_block(1024) == 4 and lanes.default_block(1025) == 32


# --- the batch-last dead-time kernel against the reference kernel ----------------------------

#: (plant, structure, tf, gains, b, c): every kind of law and 2-DOF weighting, one unstable pair
DELAY_LOOPS = [
    (([1], [1, 1]), "PI", 0.0, (0.5, 0.5, 0.0), 1.0, 1.0),
    (([1], [1, 1]), "PI", 0.0, (0.5, 0.5, 0.0), 0.5, 1.0),
    (([1], [1, 2, 1]), "PID", 0.0, (1.0, 0.6, 0.5), 1.0, 1.0),  # the ideal derivative's jump
    (([1], [1, 2, 1]), "PID", 0.0, (1.0, 0.6, 0.5), 0.5, 0.0),
    (([1], [1, 2, 1]), "PIDF", 0.05, (1.2, 0.5, 0.4), 1.0, 0.5),
    (([1, 0.5], [1, 1]), "PIDF", 0.1, (0.4, 0.3, 0.1), 1.0, 1.0),  # biproper
    (([1], [1, 1]), "PI", 0.0, (100.0, 100.0, 0.0), 1.0, 1.0),  # diverging: clipped, finite
]
DELAY_STEPS = 600
DELAY_RING = 128


def _delay_batch(dead_steps):
    from sostiae_jax.plant import as_plant

    loops, gains = [], []
    for (plant, structure, tf, g, b, c), steps in zip(
        DELAY_LOOPS, itertools.cycle(dead_steps), strict=False
    ):
        p = as_plant(plant)
        loops.append(lane(p, structure, tf, b, c, 0.01, steps, pad=2 - p.order))
        gains.append(g)
    count = len(loops)
    exo = np.array([RUNS["setpoint"]] * count + [RUNS["load"]] * count)
    return stack(loops + loops), jnp.asarray(np.array(gains * 2, dtype=float)), jnp.asarray(exo)


@functools.cache
def _delay_kernels(block):
    reference = jax.jit(
        jax.vmap(functools.partial(simulate.delay_response, n_steps=DELAY_STEPS, ring=DELAY_RING))
    )
    ours = jax.jit(
        functools.partial(
            lanes.delay_response_lanes,
            n_steps=DELAY_STEPS,
            ring=DELAY_RING,
            block=block,
            with_u=True,
        )
    )
    return reference, ours


@pytest.mark.parametrize(
    "dead_steps, block",
    [((1, 2, 3, 5, 50), 1), ((2, 3, 7), 2), ((4, 9, 13, 100), 4), ((8, 9, 13, 100), 8)],
)
def test_delay_response_lanes_is_the_reference_kernel(dead_steps, block):
    # block = the shortest dead time reads the sample its block writes first (the last row)
    assert lanes.delay_block(dead_steps) == block
    arrays, gains, exo = _delay_batch(dead_steps)
    reference, ours = _delay_kernels(block)
    y_ref, u_ref = (np.asarray(x) for x in reference(arrays, gains, exo))
    y, u, ok = (np.asarray(x) for x in ours(arrays, gains, exo))
    assert y.shape == u.shape == (DELAY_STEPS + 1, gains.shape[0]) and np.all(ok)
    scale = np.maximum(1.0, np.abs(y_ref.T).max(axis=0))
    np.testing.assert_allclose(y, y_ref.T, rtol=1e-10, atol=1e-10 * scale.max())
    scale = np.maximum(1.0, np.abs(u_ref.T).max(axis=0))
    np.testing.assert_allclose(u, u_ref.T, rtol=1e-10, atol=1e-10 * scale.max())
    assert np.all(np.isfinite(y)) and np.max(np.abs(y)) > 1e6  # the diverging lane


def test_delay_block_is_a_power_of_two_within_the_shortest_dead_time():
    assert [lanes.delay_block([m]) for m in (1, 2, 3, 4, 7, 8, 9, 100)] == [1, 2, 2, 4, 4, 8, 8, 8]
    assert lanes.delay_block([12, 5, 40]) == 4


def test_the_kernels_jitted_helpers_leave_the_program_as_written_out(monkeypatch):
    """``_mm``, ``_mv``, ``_augmented`` (lanes) and the device step's helpers are jitted with
    ``inline=True`` so that a program traces each shape once: the traced program is the one
    the plain functions give, equation for equation (so the compiled code, and every result,
    is the same)."""
    from sostiae_jax import gauss_newton

    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(5, 5, 6)) * 0.7)
    jac = jnp.asarray(rng.normal(size=(3, 4, 9)))
    r, weights = jnp.asarray(rng.normal(size=(4, 9))), jnp.ones((4, 9))
    hessian = jnp.asarray(rng.normal(size=(6, 4)))

    def programs():
        def step(x, jac, r, weights, hessian):
            d = jnp.ones((4, 3))
            along = gauss_newton._along(jac, d)
            value = gauss_newton._model_value(r + along, weights, None)
            solved = gauss_newton._solve_device(
                gauss_newton._assemble(hessian) + 4 * jnp.eye(3), d, jnp.ones((4, 3))
            )
            return lanes.expm_lanes(x)[0], lanes._mv(x, x[0]), value, solved

        return str(jax.make_jaxpr(step)(x, jac, r, weights, hessian))

    jitted = programs()
    assert "pjit" not in jitted  # inlined
    for module, name in (
        (lanes, "_mm"),
        (lanes, "_mv"),
        (gauss_newton, "_along"),
        (gauss_newton, "_model_value"),
        (gauss_newton, "_assemble"),
    ):
        monkeypatch.setattr(module, name, getattr(module, name).__wrapped__)
    monkeypatch.setattr(
        gauss_newton, "_solve_device", functools.partial(gauss_newton._solve, xp=jnp)
    )
    assert programs() == jitted
