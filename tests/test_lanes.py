"""The batch-last kernel against SciPy's expm and python-control's step responses."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from reference import stack
from test_simulate import (
    CONTINUOUS,
    DIVERGING,
    N_STEPS,
    RUNS,
    continuous_lanes,
    expected_continuous,
)

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import lanes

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


def test_default_block():
    assert lanes.default_block(1024) == 4 and lanes.default_block(1025) == 32
