"""The batch-last kernel and the Gauss-Newton search, against independent computations."""

import control
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from reference import controller
from test_simulate import T, _loop

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import api, as_plant, lanes
from sostiae_jax import optimize as opt


@pytest.mark.parametrize("norm", [1e-3, 0.3, 5.0, 300.0])
def test_expm_lanes_matches_scipy(norm):
    rng = np.random.default_rng(1)
    mats = rng.normal(size=(6, 7, 7))
    mats *= norm / np.abs(mats).sum(axis=1).max(axis=1)[:, None, None]
    mats[:, 0, 0] -= norm  # keep the exponentials of moderate size
    got, ok = lanes.expm_lanes(jnp.asarray(np.moveaxis(mats, 0, -1)))
    got = np.moveaxis(np.asarray(got), -1, 0)
    expected = np.stack([scipy.linalg.expm(m) for m in mats])
    assert np.all(np.asarray(ok))
    scale = np.abs(expected).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(got - expected) / scale) < 1e-11


def test_expm_lanes_flags_non_finite_lanes():
    mats = np.zeros((2, 2, 2))
    mats[..., 1] = np.nan
    _, ok = lanes.expm_lanes(jnp.asarray(mats))
    assert list(np.asarray(ok)) == [True, False]


LOOPS = [
    ([1], [1, 1], (0.8218, 1.3517, 0.3), "PID", 0.0),
    ([1], [1, 3, 3, 1], (2.8653, 1.1718, 2.6221), "PID", 0.0),
    ([-0.5, 1], [1, 3, 3, 1], (0.4, 0.3, 0.0), "PI", 0.0),
    ([1, 0.5], [1, 1], (1.0, 1.0, 0.3), "PIDF", 0.1),
    ([1], [1, 1, 0], (0.5, 0.05, 0.8), "PIDF", 0.2),
    ([1], [1, 1, -2], (4.0, 1.0, 2.0), "PID", 0.0),
]


@pytest.mark.parametrize("block", [4, 32])
def test_step_response_lanes_matches_python_control(block):
    """All six loops in one batch (padded to one order), against control.step_response."""
    loops = [
        _loop(as_plant((num, den)), structure, tf, pad=6 - len(den))
        for num, den, _, structure, tf in LOOPS
    ]
    batch = type(loops[0])(*[jnp.stack([getattr(lp, f) for lp in loops]) for f in loops[0]._fields])
    gains = jnp.asarray([g for _, _, g, _, _ in LOOPS])
    y, ok = lanes.step_response_lanes(batch, gains, len(T) - 1, block)
    assert np.all(np.asarray(ok))
    for k, (num, den, g, structure, tf) in enumerate(LOOPS):
        closed = control.feedback(controller(*g, structure, tf) * control.tf(num, den), 1)
        _, expected = control.step_response(closed, T)
        np.testing.assert_allclose(np.asarray(y[:, k]), expected, atol=1e-9)


@pytest.fixture(scope="module")
def chunk():
    cases = [
        sostiae_jax.make_case(([1], [1, 2, 1]), 2.5, 1.0),
        sostiae_jax.make_case(([1], [1, 3, 3, 1]), 4.0, 8.0, "PI"),
    ]
    options = sostiae_jax.TuneOptions()
    return api._make_chunk([api._prepare(c, options) for c in cases], 2)


def _independent_objective(case, gains, grid):
    """Trapezoidal IAE to the target from control.step_response (no package simulator)."""
    t = np.arange(grid.n_steps + 1) * grid.dt
    closed = control.feedback(
        controller(*gains, case.structure, case.tf) * control.tf(case.plant.num, case.plant.den), 1
    )
    _, y = control.step_response(closed, t)
    target = sostiae_jax.target_response(t, case.ts, case.po)
    return np.trapezoid(np.abs(target - y), t)


def test_objective_and_jacobian_against_python_control(chunk):
    theta = np.array([[[0.8, 0.6, 0.2], [0.5, 0.3, 0.0]]])
    lin = opt.objective_and_jacobian(
        chunk.report_cases, jnp.asarray(theta), chunk.n_report, 0, False
    )
    for b, item in enumerate(chunk.items):
        gains = theta[0, b] * item.scale
        expected = _independent_objective(item.case, gains, item.report)
        assert float(lin.f[0, b]) == pytest.approx(expected, rel=1e-7)
        # central differences of the independent objective
        for i in range(3 if item.case.structure != "PI" else 2):
            h = 1e-5
            shifted = [theta[0, b].copy(), theta[0, b].copy()]
            shifted[0][i] += h
            shifted[1][i] -= h
            values = [
                _independent_objective(item.case, s * item.scale, item.report) for s in shifted
            ]
            assert float(lin.g[0, b, i]) == pytest.approx(
                (values[0] - values[1]) / (2 * h), rel=1e-3, abs=1e-6
            )


def test_objective_batch_equals_objective_and_jacobian(chunk):
    theta = jnp.asarray(
        np.array([[[0.8, 0.6, 0.2], [0.5, 0.3, 0.0]], [[1.5, 0.2, 0.1], [2.0, 1.0, 0.0]]])
    )
    f = opt.objective_batch(chunk.search_cases, theta, chunk.n_search, 0, False)
    lin = opt.objective_and_jacobian(chunk.search_cases, theta, chunk.n_search, 0, False)
    np.testing.assert_allclose(np.asarray(f), np.asarray(lin.f), rtol=1e-12)


def _linear_problem(d_true, count=4, n=200, seed=0):
    """e = J d_true exactly (zero residual at d_true): an L1 problem with a known minimiser."""
    rng = np.random.default_rng(seed)
    jac = rng.normal(size=(3, n, 1, count))
    e = np.einsum("ink,ki->nk", jac[:, :, 0], d_true)[:, None, :]
    lin = opt.Linearisation(
        f=np.zeros((1, count)),
        g=-np.einsum("ink,nk->ki", jac[:, :, 0], np.sign(e[:, 0]))[None],
        e=e,
        jac=jac,
        p=np.zeros((0, 1, count)),
        jac_p=np.zeros((3, 0, 1, count)),
    )
    return lin, np.full((n, count), 0.01)


def test_gauss_newton_step_solves_a_zero_residual_l1_problem():
    d_true = np.array([[0.3, -0.2, 0.5], [1.0, 2.0, -1.0], [0.0, 0.1, 0.0], [-0.4, 0.4, 0.2]])
    lin, weights = _linear_problem(d_true)
    theta = np.zeros((4, 3))
    step = opt.gauss_newton_step(
        lin, weights, theta, np.full((4, 3), -10.0), np.full((4, 3), 10.0), inner=8
    )
    # IRLS converges linearly (here about 4x per solve); the outer iteration carries on from there
    np.testing.assert_allclose(step, d_true, atol=1e-4)


def test_gauss_newton_step_holds_gains_on_their_bounds():
    d_true = np.array([[0.3, -0.2, 0.5]] * 4)
    lin, weights = _linear_problem(d_true)
    theta = np.zeros((4, 3))
    lower = np.zeros((4, 3))  # Ki is on its lower bound and wants to decrease
    upper = np.full((4, 3), 10.0)
    upper[:, 2] = 0.0  # Kd fixed (PI)
    step = opt.gauss_newton_step(lin, weights, theta, lower, upper)
    assert np.all(step[:, 1] == 0.0) and np.all(step[:, 2] == 0.0)
    assert np.all(step[:, 0] > 0.0)


def test_projected_gauss_newton_never_rises_and_respects_bounds():
    """f = sum |theta - a| with exact Newton-like steps toward a; the box cuts the minimiser."""
    a = np.array([[0.5, -1.0, 2.0], [3.0, 0.2, 0.1]])
    lower, upper = np.zeros((2, 3)), np.full((2, 3), 1.0)
    history = []

    def evaluate(theta):
        f = np.abs(theta - a).sum(axis=1)
        history.append(f)
        return f, 2.0 * (a - theta)  # overshooting steps: the backtracking must cut them

    theta, f, evaluations = opt.projected_gauss_newton(
        evaluate, np.full((2, 3), 0.9), lower, upper, 60
    )
    assert np.all((theta >= lower) & (theta <= upper))
    np.testing.assert_allclose(theta, np.clip(a, lower, upper), atol=1e-6)
    best = np.minimum.accumulate(np.array(history), axis=0)
    assert np.all(f <= best[-1] + 1e-15)
    assert evaluations < 60  # converged lanes stop the loop
