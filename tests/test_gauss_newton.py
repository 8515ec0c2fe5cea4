"""The Gauss-Newton step and loop on problems with known minimisers (no simulator involved)."""

import numpy as np
import pytest

from sostiae_jax.gauss_newton import (
    Members,
    aggregate,
    gauss_newton_step,
    projected_gauss_newton,
)
from sostiae_jax.objective import Linearisation


def _linear_problem(d_true, count=4, n=200, seed=0):
    """r(d) = r0 + J d with r0 = -J d_true: zero residual at d_true, a known L1 minimiser."""
    rng = np.random.default_rng(seed)
    jac = rng.normal(size=(3, n, 1, count))
    r0 = -np.einsum("ink,ki->nk", jac[:, :, 0], d_true)[:, None, :]
    lin = Linearisation(
        f=np.abs(r0).sum(axis=0) * 0.01,
        g=np.einsum("ink,nk->ki", jac[:, :, 0], np.sign(r0[:, 0]))[None] * 0.01,
        r=r0,
        jac=jac,
    )
    return lin, np.full((n, count), 0.01)


def test_step_solves_a_zero_residual_l1_problem():
    d_true = np.array([[0.3, -0.2, 0.5], [1.0, 2.0, -1.0], [0.0, 0.1, 0.0], [-0.4, 0.4, 0.2]])
    lin, weights = _linear_problem(d_true)
    box = (np.full((4, 3), -10.0), np.full((4, 3), 10.0))
    step = gauss_newton_step([(lin, weights, None)], np.zeros((4, 3)), *box, inner=8)
    # IRLS converges linearly (about 4x per solve); the outer iteration carries on from there
    np.testing.assert_allclose(step, d_true, atol=1e-4)


def _least_squares_problem():
    """Two lanes of L2 rows ``(lin, weights, box, expected)``: the linearised problem is
    quadratic, so one solve is exact (``expected`` by ``np.linalg.lstsq``)."""
    rng = np.random.default_rng(2)
    jac = rng.normal(size=(3, 50, 1, 2))
    r0 = rng.normal(size=(50, 1, 2))
    weights = rng.uniform(0.5, 2.0, size=(50, 2))
    lin = Linearisation(np.zeros((1, 2)), np.zeros((1, 2, 3)), r0, jac)
    box = (np.full((2, 3), -1e3), np.full((2, 3), 1e3))
    expected = []
    for k in range(2):
        a = jac[:, :, 0, k].T * np.sqrt(weights[:, k])[:, None]
        expected.append(np.linalg.lstsq(a, -r0[:, 0, k] * np.sqrt(weights[:, k]), rcond=None)[0])
    return lin, weights, box, np.array(expected)


def test_step_solves_a_least_squares_problem_in_one_solve():
    lin, weights, box, expected = _least_squares_problem()
    step = gauss_newton_step(
        [(lin, weights, np.ones((50, 2), bool))], np.zeros((2, 3)), *box, inner=1
    )
    np.testing.assert_allclose(step, expected, rtol=1e-5)


def test_step_holds_gains_on_their_bounds():
    d_true = np.array([[0.3, -0.2, 0.5]] * 4)
    lin, weights = _linear_problem(d_true)
    lower, upper = np.zeros((4, 3)), np.full((4, 3), 10.0)
    upper[:, 2] = 0.0  # Kd fixed (PI); Ki on its lower bound wants to decrease
    step = gauss_newton_step([(lin, weights, None)], np.zeros((4, 3)), lower, upper)
    assert np.all(step[:, 1] == 0.0) and np.all(step[:, 2] == 0.0)
    assert np.all(step[:, 0] > 0.0)


def _two_members(n=120, seed=4):
    """Two lanes, each an L1 objective of linear residuals ``r_m = r0_m + J_m d`` (residuals
    spread over many rows, as over the time samples of a response)."""
    rng = np.random.default_rng(seed)
    jac = rng.normal(size=(3, n, 1, 2))
    r0 = rng.normal(size=(n, 1, 2)) + np.array([1.0, -1.0])
    weights = np.full((n, 2), 1.0 / n)
    f = np.abs(r0[:, 0]).mean(axis=0)[None]
    g = np.einsum("ink,nk->ki", jac[:, :, 0], np.sign(r0[:, 0]))[None] / n
    return Linearisation(f, g, r0, jac), weights


def _lp_minimax(lin, weights, member_weights=None):
    """The exact minimiser of max_m (or the weighted mean) of sum_k w |r0 + J d| by linear
    programming (scipy.optimize.linprog): an independent reference."""
    import scipy.optimize

    n = lin.r.shape[0]
    jac, r0 = lin.jac[:, :, 0], lin.r[:, 0]
    # variables: d (3), t, s (n x 2 absolute values)
    count = 4 + 2 * n
    c = np.zeros(count)
    rows, rhs = [], []
    for m in range(2):
        for k in range(n):
            for sign in (1.0, -1.0):  # s_km >= sign (r0 + J d)
                row = np.zeros(count)
                row[:3] = sign * jac[:, k, m]
                row[4 + m * n + k] = -1.0
                rows.append(row)
                rhs.append(-sign * r0[k, m])
    if member_weights is None:
        c[3] = 1.0
        for m in range(2):  # sum_k w s_km <= t
            row = np.zeros(count)
            row[4 + m * n : 4 + (m + 1) * n] = weights[:, m]
            row[3] = -1.0
            rows.append(row)
            rhs.append(0.0)
    else:
        for m in range(2):
            c[4 + m * n : 4 + (m + 1) * n] = member_weights[m] * weights[:, m]
    bounds = [(-10, 10)] * 3 + [(None, None)] + [(0, None)] * (2 * n)
    result = scipy.optimize.linprog(c, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds)
    return result.x[:3], result.fun


def _values(lin, weights, d):
    r = lin.r[:, 0] + np.einsum("ink,i->nk", lin.jac[:, :, 0], d)
    return np.sum(weights * np.abs(r), axis=0)


def test_robust_max_step_goes_to_the_minimax_point():
    lin, weights = _two_members()
    _, expected = _lp_minimax(lin, weights)
    members = Members(np.array([[0, 1]]), np.array([[0.5, 0.5]]), np.array([True]))
    box = (np.full((1, 3), -10.0), np.full((1, 3), 10.0))
    step = gauss_newton_step([(lin, weights, None)], np.zeros((1, 3)), *box, members, inner=8)
    values = _values(lin, weights, step[0])
    # the tie is found: both members are at the minimax value (a mean design would not be)
    assert max(values) == pytest.approx(expected, rel=2e-3)
    assert abs(values[0] - values[1]) < 5e-3 * expected


def test_robust_mean_step_minimises_the_weighted_mean():
    lin, weights = _two_members()
    _, expected = _lp_minimax(lin, weights, member_weights=(0.8, 0.2))
    members = Members(np.array([[0, 1]]), np.array([[0.8, 0.2]]), np.array([False]))
    box = (np.full((1, 3), -10.0), np.full((1, 3), 10.0))
    step = gauss_newton_step([(lin, weights, None)], np.zeros((1, 3)), *box, members, inner=12)
    assert np.dot([0.8, 0.2], _values(lin, weights, step[0])) == pytest.approx(expected, rel=1e-3)


def test_aggregate():
    values = np.array([1.0, 4.0, 2.0, np.inf])
    members = Members(
        np.array([[0, 1], [2, 3], [2, 0]]),
        np.array([[0.25, 0.75], [1.0, 0.0], [0.5, 0.5]]),
        np.array([False, True, True]),
    )
    np.testing.assert_allclose(aggregate(values, members), [3.25, 2.0, 2.0])
    assert aggregate(values, None) is values


def test_projected_gauss_newton_never_rises_and_respects_bounds():
    """f = sum |theta - a| with overshooting steps toward a; the box cuts the minimiser."""
    a = np.array([[0.5, -1.0, 2.0], [3.0, 0.2, 0.1]])
    lower, upper = np.zeros((2, 3)), np.full((2, 3), 1.0)
    history = []

    def evaluate(theta, active):
        f = np.abs(theta - a).sum(axis=1)
        history.append(f)
        return f, 2.0 * (a - theta)  # overshooting steps: the backtracking must cut them

    theta, f, evaluations = projected_gauss_newton(evaluate, np.full((2, 3), 0.9), lower, upper, 60)
    assert np.all((theta >= lower) & (theta <= upper))
    np.testing.assert_allclose(theta, np.clip(a, lower, upper), atol=1e-6)
    best = np.minimum.accumulate(np.array(history), axis=0)
    assert np.all(f <= best[-1] + 1e-15)
    assert evaluations < 60  # converged problems stop the loop


def test_a_problem_whose_step_is_zero_is_frozen_without_trying_it():
    """Problem 0's step is zero at its start (its model sees no descent): every try would
    evaluate its current point again, so it is not evaluated again; problem 1 goes on."""
    a = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.5]])
    actives = []

    def evaluate(theta, active):
        actives.append(active.copy())
        f = np.abs(theta - a).sum(axis=1) + np.array([1.0, 0.0])
        step = 1.5 * (a - theta)  # problem 1: overshooting steps, each try halves its error
        step[0] = 0.0
        return f, step

    start = np.full((2, 3), 0.25)
    box = (np.zeros((2, 3)), np.ones((2, 3)))
    theta, f, evaluations = projected_gauss_newton(evaluate, start, *box, 30)
    assert all(not active[0] for active in actives[1:])
    np.testing.assert_array_equal(theta[0], start[0])
    assert f[0] == pytest.approx(1.75)
    np.testing.assert_allclose(theta[1], a[1], atol=1e-6)
    assert evaluations > 5  # problem 1 kept the loop going


def test_problems_not_to_solve_are_never_active_and_stay_at_their_start():
    """``solve`` False (a chunk's padding): never evaluated as active, left at its start (the
    evaluation may give it anything, here inf), while the others converge as without it."""
    a = np.array([[0.2, 0.4, 0.6], [0.5, 0.5, 0.5], [0.7, 0.1, 0.3]])
    actives = []

    def evaluate(theta, active):
        actives.append(active.copy())
        f = np.where(active, np.abs(theta - a).sum(axis=1), np.inf)
        return f, np.where(active[:, None], a - theta, 0.0)

    start = np.full((3, 3), 0.25)
    box = (np.zeros((3, 3)), np.ones((3, 3)))
    solve = np.array([True, False, True])
    theta, f, _ = projected_gauss_newton(evaluate, start, *box, 30, solve=solve)
    assert all(not active[1] for active in actives)
    np.testing.assert_array_equal(theta[1], start[1])
    np.testing.assert_allclose(theta[[0, 2]], a[[0, 2]], atol=1e-9)
    free, _, _ = projected_gauss_newton(evaluate, start, *box, 30)
    np.testing.assert_array_equal(theta[[0, 2]], free[[0, 2]])


def _device(lin, weights, quadratic, theta, lower, upper, inner=4):
    """``_device_step`` on host arrays, every pair of consecutive rows one segment."""
    import jax.numpy as jnp

    from sostiae_jax.gauss_newton import _device_step

    device_lin = Linearisation(*(jnp.asarray(x) for x in lin))
    chain = np.ones(lin.r.shape[0] - 1, bool)
    q = None if quadratic is None else jnp.asarray(quadratic)
    args = (jnp.asarray(weights), q, jnp.asarray(theta), lower, upper, inner, chain)
    return np.asarray(_device_step(device_lin, *args))


def _interpolated(r, jac, weights, chain, d):
    """The objective that ``segment_model`` describes, from its definition: the trapezoid sum
    ``sum w |r|`` with, on each linked segment where ``r`` changes sign, ``h (|u| + |v|) / 2``
    replaced by ``h (u^2 + v^2) / (2 |u - v|)`` (``r (K, n)``, ``jac (3, K, n)``)."""
    rd = r + np.einsum("ikn,ki->kn", jac, d)
    total = np.sum(weights * np.abs(rd), axis=1)
    u, v = rd[:, :-1], rd[:, 1:]
    h = 0.5 * (weights[:, :-1] + weights[:, 1:])
    cross = chain & (u * v < 0)
    exact = h * (u * u + v * v) / (2 * np.where(cross, np.abs(u - v), 1.0))
    return total + np.sum(np.where(cross, exact - h * (np.abs(u) + np.abs(v)) / 2, 0.0), axis=1)


def test_the_segment_model_is_the_integral_of_the_interpolated_residual():
    """On a sampled residual with several sign changes: the model's objective is the integral
    of ``|r|`` over the straight lines between samples (by dense quadrature), and the gradient
    and Hessian that ``segment_model`` gives are its derivatives (by central differences)."""
    import jax.numpy as jnp

    from sostiae_jax.gauss_newton import _PAIRS, segment_model

    n, h = 60, 0.05
    t = np.arange(n) * h
    r = np.stack([np.sin(2.0 * t + 0.4) + 0.1, np.cos(3.1 * t) * np.exp(-0.3 * t) - 0.05])
    rng = np.random.default_rng(3)
    jac = (
        np.stack(
            [
                np.stack([np.cos(a * t + b) for a, b in rng.uniform(0.2, 2.0, (2, 2))])
                for _ in range(3)
            ]
        )
        * 0.3
    )
    weights = np.full((2, n), h)
    weights[:, [0, -1]] = h / 2
    chain = np.ones((2, n - 1), bool)
    d0 = np.array([[0.05, -0.02, 0.01], [0.0, 0.03, -0.04]])
    # the objective: the integral of |linear interpolation| (no crossing in the end segments)
    rd = r + np.einsum("ikn,ki->kn", jac, d0)
    assert np.all(rd[:, 0] * rd[:, 1] > 0) and np.all(rd[:, -2] * rd[:, -1] > 0)
    dense = np.linspace(0.0, t[-1], 200001)
    for k in range(2):
        quadrature = np.trapezoid(np.abs(np.interp(dense, t, rd[k])), dense)
        assert _interpolated(r, jac, weights, chain, d0)[k] == pytest.approx(quadrature, rel=1e-7)
    hessian, correction = segment_model(
        jnp.asarray(rd), jnp.asarray(jac), jnp.asarray(weights), jnp.asarray(chain)
    )
    gradient = np.einsum("kn,ikn->ki", weights * np.sign(rd) + np.asarray(correction), jac)
    eps = 1e-6
    for i in range(3):
        e = np.zeros(3)
        e[i] = eps
        up = _interpolated(r, jac, weights, chain, d0 + e)
        down = _interpolated(r, jac, weights, chain, d0 - e)
        np.testing.assert_allclose(gradient[:, i], (up - down) / (2 * eps), rtol=1e-6)

    def grad_at(d, i):
        rr = r + np.einsum("ikn,ki->kn", jac, d)
        _, c = segment_model(
            jnp.asarray(rr), jnp.asarray(jac), jnp.asarray(weights), jnp.asarray(chain)
        )
        return np.einsum("kn,kn->k", weights * np.sign(rr) + np.asarray(c), jac[i])

    for (i, j), entry in zip(_PAIRS, np.asarray(hessian), strict=True):
        e = np.zeros(3)
        e[j] = eps
        numeric = (grad_at(d0 + e, i) - grad_at(d0 - e, i)) / (2 * eps)
        np.testing.assert_allclose(entry, numeric, rtol=1e-4, atol=1e-9)


def test_the_device_step_solves_linear_problems():
    """The default path's step (Newton on the interpolated model, in jax.numpy): an L1 problem
    with a zero-residual minimiser, a least-squares problem in one pass, gains held on their
    bounds, and never above the IRLS step of the host (the LP optimum as the reference)."""
    d_true = np.array([[0.3, -0.2, 0.5], [1.0, 2.0, -1.0], [0.0, 0.1, 0.0], [-0.4, 0.4, 0.2]])
    lin, weights = _linear_problem(d_true)
    box = (np.full((4, 3), -10.0), np.full((4, 3), 10.0))
    step = _device(lin, weights, None, np.zeros((4, 3)), *box)
    np.testing.assert_allclose(step, d_true, atol=1e-6)
    # held: Kd fixed (PI), Ki on its lower bound wants to decrease
    lower, upper = np.zeros((4, 3)), np.full((4, 3), 10.0)
    upper[:, 2] = 0.0
    held = _device(
        *_linear_problem(np.array([[0.3, -0.2, 0.5]] * 4)), None, np.zeros((4, 3)), lower, upper
    )
    assert np.all(held[:, 1:] == 0.0) and np.all(held[:, 0] > 0.0)
    # L2 rows: one pass is the weighted least-squares solution
    squares, w2, wide, expected = _least_squares_problem()
    step = _device(squares, w2, np.ones((50, 2), bool), np.zeros((2, 3)), *wide, inner=1)
    np.testing.assert_allclose(step, expected, rtol=1e-5)
    # a problem with no zero residual: at or below IRLS, near the exact minimiser
    members, member_w = _two_members()
    box2 = (np.full((2, 3), -10.0), np.full((2, 3), 10.0))
    for inner in (1, 4):
        device = _device(members, member_w, None, np.zeros((2, 3)), *box2, inner=inner)
        host = gauss_newton_step([(members, member_w, None)], np.zeros((2, 3)), *box2, inner=inner)
        for k in range(2):
            ours = _values(members, member_w, device[k])[k]
            assert ours <= _values(members, member_w, host[k])[k] * (1 + 1e-12)
    for k in range(2):
        optimum = _lp_l1(members.r[:, 0, k], members.jac[:, :, 0, k], member_w[:, k])
        assert _values(members, member_w, device[k])[k] <= optimum * (1 + 1e-3)


def _lp_l1(r0, jac, weights):
    """``min_d sum w |r0 + J' d|`` by linear programming (scipy.optimize.linprog)."""
    import scipy.optimize

    n = r0.size
    c = np.concatenate([np.zeros(3), weights])
    eye = np.eye(n)
    a_ub = np.block([[jac.T, -eye], [-jac.T, -eye]])
    b_ub = np.concatenate([-r0, r0])
    bounds = [(-10, 10)] * 3 + [(0, None)] * n
    return scipy.optimize.linprog(c, A_ub=a_ub, b_ub=b_ub, bounds=bounds).fun


def test_the_jitted_irls_step_is_the_host_step():
    """The refinement's jitted step (``_device_step`` without ``chain``, jax.numpy) against
    ``gauss_newton_step`` (NumPy) on L1 rows with gains held on bounds and on L2 rows."""
    import jax.numpy as jnp

    from sostiae_jax.gauss_newton import _device_step

    d_true = np.array([[0.3, -0.2, 0.5], [1.0, 2.0, -1.0], [0.0, 0.1, 0.0], [-0.4, 0.4, 0.2]])
    lin, weights = _linear_problem(d_true)
    lower, upper = np.zeros((4, 3)), np.full((4, 3), 10.0)
    upper[2, 2] = 0.0
    theta = np.zeros((4, 3))
    host = gauss_newton_step([(lin, weights, None)], theta, lower, upper)
    device_lin = Linearisation(*(jnp.asarray(x) for x in lin))
    device = _device_step(
        device_lin, jnp.asarray(weights), None, jnp.asarray(theta), lower, upper, 4
    )
    np.testing.assert_allclose(np.asarray(device), host, rtol=1e-9, atol=1e-12)
    quadratic = np.zeros(weights.shape, bool)
    quadratic[::3] = True
    host = gauss_newton_step([(lin, weights, quadratic)], theta, lower - 5, upper)
    device = _device_step(
        device_lin,
        jnp.asarray(weights),
        jnp.asarray(quadratic),
        jnp.asarray(theta),
        lower - 5,
        upper,
        4,
    )
    np.testing.assert_allclose(np.asarray(device), host, rtol=1e-9, atol=1e-12)


def test_the_segment_model_of_a_single_row_is_zero():
    # one row has no segment: no curvature and no correction (shapes kept)
    import jax.numpy as jnp

    from sostiae_jax.gauss_newton import segment_model

    r = jnp.asarray([[0.3], [-0.2]])
    hessian, correction = segment_model(
        r, jnp.ones((3, 2, 1)), jnp.ones((2, 1)), jnp.ones((2, 0), dtype=bool)
    )
    assert hessian.shape == (6, 2) and correction.shape == (2, 1)
    assert not np.any(np.asarray(hessian)) and not np.any(np.asarray(correction))


def test_the_closed_form_solve_is_the_damped_systems_solution():
    """``_solve`` (symmetric elimination without pivoting, in closed form) against
    ``np.linalg.solve`` (LU with pivoting) on the damped system it describes: symmetric
    positive semidefinite Hessians from well to badly conditioned (1e-10 of the largest
    eigenvalue), zero rows, held gains (``free = 0``: that gain's step is 0) and non-finite
    entries (taken as 0), in NumPy and in ``jax.numpy``."""
    import jax.numpy as jnp

    from sostiae_jax.gauss_newton import DAMPING, _solve, _solve_device

    rng = np.random.default_rng(11)
    count = 400
    basis = np.linalg.qr(rng.normal(size=(count, 3, 3)))[0]
    spread = 10.0 ** rng.uniform(-10, 0, size=(count, 3)) * 10.0 ** rng.uniform(-6, 6, (count, 1))
    hessian = np.einsum("kij,kj,klj->kil", basis, spread, basis)
    hessian[:20] = 0.0  # no curvature at all (a lane whose rows all have zero weight)
    hessian[20:40, 1, :] = hessian[20:40, :, 1] = 0.0  # a gain that moves nothing
    gradient = rng.normal(size=(count, 3)) * 10.0 ** rng.uniform(-3, 3, (count, 1))
    free = (rng.uniform(size=(count, 3)) > 0.2).astype(float)
    hessian[40, 0, 0] = np.inf  # cleaned to 0, as the LU path cleans it
    gradient[41, 2] = np.nan

    diag = np.einsum("...ii->...i", hessian)
    scale = np.maximum(diag, 1e-12 * diag.max(axis=-1, keepdims=True) + 1e-300)
    eye = np.eye(3)
    with np.errstate(invalid="ignore"):
        system = hessian + DAMPING * scale[..., :, None] * eye
    system = free[..., :, None] * system * free[..., None, :] + (1 - free)[..., :, None] * eye
    system = np.where(np.isfinite(system), system, 0.0) + 1e-300 * eye
    rhs = free * np.where(np.isfinite(gradient), gradient, 0.0)
    expected = -np.linalg.solve(system, rhs[..., None])[..., 0]

    with np.errstate(invalid="ignore", over="ignore"):
        got = _solve(hessian, gradient, free)
    device = np.asarray(
        _solve_device(jnp.asarray(hessian), jnp.asarray(gradient), jnp.asarray(free))
    )
    assert np.all(got[free == 0] == 0.0)
    finite = np.all(np.isfinite(expected), axis=1)
    # the residual of the system, relative to its scale: elimination is backward stable for
    # a symmetric positive definite system, whatever its condition
    for solution in (got, device):
        assert np.array_equal(np.all(np.isfinite(solution), axis=1), finite)
        residual = np.einsum("kij,kj->ki", system, -solution[finite]) - rhs[finite]
        size = np.einsum("kij,kj->ki", np.abs(system), np.abs(solution[finite])) + np.abs(
            rhs[finite]
        )
        assert np.max(np.abs(residual) / np.maximum(size, 1e-300)) < 1e-13
    # forward error: at most about the condition number times the rounding
    well = finite & (np.linalg.cond(system) < 1e6)
    assert np.sum(well) > count // 2
    for solution in (got, device):
        np.testing.assert_allclose(solution[well], expected[well], rtol=1e-8, atol=0)
