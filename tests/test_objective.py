"""sostiae_jax.objective: the search's objective (``tests/reference.py``'s ``search_objective``,
the package's simulator on the reporting grid) against independent computations, block by
block: each criterion (IAE, ISE, ITAE of target - y), the load block, the u, Ms/Mt and noise
penalties (zero when a limit is met), for continuous loops, a dead time and a sampled
controller. That the tuner reaches this objective's minimum is in tests/test_api.py."""

import numpy as np
import pytest
from reference import (
    criterion,
    eq3_target,
    python_control_runs,
    sampled_response,
    search_objective,
    search_value,
)

import sostiae_jax as sj
from sostiae_jax.batching import PENALTY, PENALTY_POINTS

TS, PO = 2.5, 1.0
CRITERIA = ("iae", "ise", "itae")


# --- the objective, block by block -----------------------------------------------------------

PLANTS = [
    ("1/(s+1)^3", "PID", None, (2.87, 1.17, 2.62)),
    ("1/(s^2+0.2*s+1)", "PIDF", 0.05, (0.5, 0.6, 0.4)),
    ("(s+0.5)/(s+1)", "PIDF", 0.1, (0.6, 1.5, 0.05)),
]


@pytest.mark.parametrize("plant, structure, tf, gains", PLANTS, ids=[p[0] for p in PLANTS])
def test_search_objective_is_each_criterion_of_python_controls_response(
    plant, structure, tf, gains
):
    for name in CRITERIA:
        case = sj.make_case(plant, TS, PO, structure, tf=tf, criterion=name)
        t = np.arange(1251) * 0.01  # the reporting grid of a 12.5 s horizon
        y, _, _ = python_control_runs(case, gains, t)
        want = criterion(name, t, eq3_target(t) - y)
        assert search_value(case, gains) == pytest.approx(want, rel=1e-9), name


def test_search_objective_with_a_dead_time_is_the_rk4_delay_lines():
    from reference import rk4_delay_response

    gains = (1.0, 0.4, 0.5)
    t_fine, y_fine = rk4_delay_response([1], [1, 2, 1], 0.5, *gains, 12.5 + 1e-9)
    t = np.arange(1251) * 0.01
    y = np.interp(t, t_fine, y_fine)
    for name in CRITERIA:
        case = sj.make_case("exp(-0.5*s)/(s+1)^2", TS, PO, "PID", criterion=name)
        want = criterion(name, t, eq3_target(t) - y)
        assert search_value(case, gains) == pytest.approx(want, rel=2e-4), name


@pytest.mark.parametrize("weight", [0.5, 4.0])
def test_search_objective_adds_the_weighted_load_iae(weight):
    gains = (2.87, 1.17, 2.62)
    t = np.arange(1251) * 0.01
    for name in ("iae", "itae"):
        case = sj.make_case("1/(s+1)^3", TS, PO, "PID", criterion=name, load_weight=weight)
        y, _, y_load = python_control_runs(case, gains, t)
        want = criterion(name, t, eq3_target(t) - y) + weight * np.trapezoid(np.abs(y_load), t)
        assert search_value(case, gains) == pytest.approx(want, rel=1e-9), name


def test_search_objective_of_a_sampled_controller_is_the_c2d_loops():
    h = TS / 20
    gains = (2.0, 0.8, 1.5)
    case = sj.make_case("1/(s+1)^3", TS, PO, "PID", sample_time=h, criterion="itae")
    result = sj.evaluate(case.plant, *gains, ts=TS, po=PO, sample_time=h)
    t = result.t
    substeps = round(h / result.dt)
    y, _ = sampled_response([1], [1, 3, 3, 1], 0, gains, "PID", 0.0, h, substeps, len(t) - 1)
    want = criterion("itae", t, eq3_target(t) - y)
    assert search_value(case, gains) == pytest.approx(want, rel=1e-7)


# a PIDF whose Ms (2.95), Mt (2.65), peak u (25 at t = 0+) and Kp + Kd/Tf (25) are all high
LIMITED = ([1], [1, 3, 3, 1], (5.0, 3.0, 2.0), 0.1)
LOOSE = {"ms_max": 1e6, "mt_max": 1e6, "u_max": 1e6, "noise_max": 1e6}


def _penalty(name, limit, t, u, omega):
    """The documented penalty, computed independently: ``PENALTY * horizon`` times the squared
    relative excess of |u| (trapezoid in time), the squared excess of |S| or |T| at the
    penalty frequencies, or the squared relative excess of Kp + Kd/Tf."""
    num, den, gains, tf = LIMITED
    weight = PENALTY * t[-1]
    if name == "u_max":
        return weight * np.trapezoid(np.maximum(np.abs(u) / limit - 1, 0) ** 2, t)
    if name == "noise_max":
        return weight * max((gains[0] + gains[2] / tf) / limit - 1, 0) ** 2
    s = 1j * omega
    c = gains[0] + gains[1] / s + gains[2] * s / (tf * s + 1)
    loop = c * np.polyval(num, s) / np.polyval(den, s)
    value = 1 / (1 + loop) if name == "ms_max" else loop / (1 + loop)
    return weight * np.sum(np.maximum(np.abs(value) - limit, 0) ** 2)


@pytest.mark.parametrize(
    "name, limit", [("ms_max", 2.5), ("mt_max", 2.0), ("u_max", 12.0), ("noise_max", 20.0)]
)
def test_each_limit_adds_its_penalty_and_nothing_when_met(name, limit):
    num, den, gains, tf = LIMITED
    t = np.arange(1251) * 0.01
    omega = np.logspace(-2, 2, PENALTY_POINTS) / TS
    case = sj.make_case((num, den), TS, PO, "PIDF", tf=tf, **{**LOOSE, name: limit})
    y, u, _ = python_control_runs(case, gains, t)
    free = criterion("iae", t, eq3_target(t) - y)
    penalty = _penalty(name, limit, t, u, omega)
    assert penalty > 10 * free  # the limit is exceeded: the penalty dominates
    assert search_value(case, gains) == pytest.approx(free + penalty, rel=1e-8)
    met = sj.make_case((num, den), TS, PO, "PIDF", tf=tf, **{**LOOSE, name: limit * 100})
    assert search_value(met, gains) == pytest.approx(free, rel=1e-12)
    result = sj.evaluate((num, den), *gains, ts=TS, po=PO, structure="PIDF", tf=tf)
    assert result.objective == pytest.approx(free, rel=1e-9)  # the report leaves penalties out


def test_a_point_that_is_not_finite_is_worst():
    case = sj.make_case("1/(s+1)^3", TS, PO, "PID")
    evaluate, _, _ = search_objective(case)  # maps a non-finite objective to 1e9
    values = evaluate(np.array([[np.nan, 1.0, 1.0], [2.87, 1.17, 2.62]]))
    assert values[0] == 1e9 and values[1] < 1.0


# --- the linearisation the Gauss-Newton step uses -------------------------------------------


@pytest.mark.parametrize("name", CRITERIA)
def test_linearise_gives_the_objective_its_gradient_and_the_model_residuals(name):
    import jax.numpy as jnp

    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.objective import linearise

    case = sj.make_case("1/(s+1)^3", TS, PO, "PID", criterion=name)
    item = prepare(Problem((case,)), sj.TuneOptions())
    batch = make_chunk([item], 1).groups[0].report  # the polish step's program: one point
    theta = np.array([2.5, 2.4, 0.8])  # normalised gains near the optimum
    lin = linearise(batch.arrays, jnp.asarray(theta[None, None]), batch.spec)
    t = np.arange(1251) * 0.01

    def independent(theta):
        y, _, _ = python_control_runs(case, theta * item.scale, t)
        return criterion(name, t, eq3_target(t) - y)

    assert float(lin.f[0, 0]) == pytest.approx(independent(theta), rel=1e-9)
    step = 1e-4
    central = [
        (independent(theta + step * e) - independent(theta - step * e)) / (2 * step)
        for e in np.eye(3)
    ]
    np.testing.assert_allclose(np.asarray(lin.g[0, 0]), central, rtol=2e-3)
    # the model: the residuals e = target - y on every sample of this grid, weighted as the
    # objective is (float32, as the Gauss-Newton model keeps them)
    y, _, _ = python_control_runs(case, theta * item.scale, t)
    residual = np.asarray(lin.r[:, 0, 0])
    np.testing.assert_allclose(residual[: t.size], eq3_target(t) - y, atol=1e-6)
    jacobian = np.asarray(lin.jac[:, : t.size, 0, 0])
    for i, e in enumerate(np.eye(3)):
        y_up, _, _ = python_control_runs(case, (theta + step * e) * item.scale, t)
        y_down, _, _ = python_control_runs(case, (theta - step * e) * item.scale, t)
        np.testing.assert_allclose(jacobian[i], -(y_up - y_down) / (2 * step), atol=1e-4)


def test_the_reporting_grids_model_points_run_on_the_model_grid():
    """A 50 s horizon keeps every 4th of its 5001 samples in the Gauss-Newton model; those
    points are simulated on a grid of 4x longer steps (exact for a step: zero-order hold),
    which must give what the full grid gives at those samples, and ``f`` stays exact."""
    import jax.numpy as jnp

    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.objective import linearise

    case = sj.make_case("1/(s+1)^3", 10.0, PO, "PID")
    item = prepare(Problem((case,)), sj.TuneOptions())
    batch = make_chunk([item], 1).groups[0].report
    assert batch.spec.model_steps > 0 and float(batch.arrays.model_stride[0]) == 4.0
    theta = jnp.asarray(np.array([0.9, 0.5, 0.3])[None, None])
    coarse = linearise(batch.arrays, theta, batch.spec)
    full = linearise(batch.arrays, theta, batch.spec._replace(model_steps=0))
    assert float(coarse.f[0, 0]) == pytest.approx(float(full.f[0, 0]), rel=1e-12)
    np.testing.assert_allclose(np.asarray(coarse.r), np.asarray(full.r), atol=1e-6)
    np.testing.assert_allclose(np.asarray(coarse.jac), np.asarray(full.jac), atol=1e-4)
    # g: the model's forward-difference gradient (every 4th sample, weights x 4)
    np.testing.assert_allclose(np.asarray(coarse.g), np.asarray(full.g), rtol=0.05, atol=1e-4)


def test_model_rows_past_a_lanes_own_samples_are_zero_on_the_model_grid():
    """In a batch of horizons, a lane with fewer model samples than the longest is padded; on
    the model grid its simulation runs on past its horizon there, and those rows must be zero
    (as the full grid's are), or the segment model would see sign changes that are not its."""
    import jax.numpy as jnp

    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.objective import linearise

    cases = [sj.make_case("1/(s+1)^3", ts, PO, "PID") for ts in (10.0, 8.0)]
    items = [prepare(Problem((case,)), sj.TuneOptions()) for case in cases]
    batch = make_chunk(items, 2).groups[0].report
    strides = np.asarray(batch.arrays.model_stride)
    lengths = -(-np.array([g.n_steps + 1 for g in batch.grids]) // strides.astype(int))
    assert batch.spec.model_steps > 0 and lengths[0] < lengths[1]  # lane 0 is padded
    theta = jnp.asarray(np.array([[0.9, 0.5, 0.3], [0.9, 0.5, 0.3]])[None])
    coarse = linearise(batch.arrays, theta, batch.spec)
    full = linearise(batch.arrays, theta, batch.spec._replace(model_steps=0))
    residual = np.asarray(coarse.r[:, 0, 0])
    assert np.all(residual[lengths[0] :] == 0.0) and np.any(residual[: lengths[0]] != 0.0)
    np.testing.assert_allclose(np.asarray(coarse.r), np.asarray(full.r), atol=1e-6)


def test_linearise_step_is_linearise_then_a_descent_step():
    """The fused program (objective, linearisation and step in one jitted call) gives the
    objective of :func:`linearise` and the host's IRLS step (:func:`gauss_newton_step`); its
    Newton step (the polish's) lowers the linearised objective at least as much as that one and
    lowers the loop's objective."""
    import jax.numpy as jnp

    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.gauss_newton import gauss_newton_step, linearise_step
    from sostiae_jax.objective import linearise, objective

    case = sj.make_case("1/(s+1)^3", 10.0, PO, "PID")
    item = prepare(Problem((case,)), sj.TuneOptions())
    batch = make_chunk([item], 1).groups[0].report
    theta = np.array([[0.9, 0.5, 0.0]])
    lower, upper = item.lower[None], item.upper[None]
    lin = linearise(batch.arrays, jnp.asarray(theta[None]), batch.spec)
    host = gauss_newton_step([(lin, batch.weights, batch.quadratic)], theta, lower, upper)
    args = (batch.arrays, jnp.asarray(theta[None]), batch.spec, jnp.asarray(batch.weights))
    f, irls, values = linearise_step(*args, None, lower, upper)  # the refinement's step
    assert float(f[0]) == float(lin.f[0, 0])
    np.testing.assert_allclose(np.asarray(irls), host, rtol=1e-4, atol=1e-9)
    # the objective at the four points simulated: here on the model grid (model_steps)
    assert values.shape == (4, 1) and float(values[0, 0]) == pytest.approx(float(f[0]), rel=1e-4)
    f, step, values = linearise_step(*args, None, lower, upper, newton=True)  # the polish's
    assert float(f[0]) == float(lin.f[0, 0]) and values.shape == (1, 1)

    def model(d):
        r = np.asarray(lin.r[:, 0, 0], float) + np.asarray(lin.jac[:, :, 0, 0], float).T @ d
        return float(np.sum(batch.weights[:, 0] * np.abs(r)))

    step = np.asarray(step)
    assert model(step[0]) <= model(host[0]) * (1 + 1e-6) < model(np.zeros(3))
    moved = np.clip(theta + step, lower, upper)
    after = float(objective(batch.arrays, jnp.asarray(moved[None]), batch.spec)[0, 0])
    assert after < float(f[0])


def test_the_polish_program_gives_the_objective_alone_on_request():
    """``linearise_step(values_only=True)`` on the reporting grid (a traced flag: one program
    for both uses) returns the objective program's value and a zero step, and with the flag
    off the objective and step of the call without it; a point whose loop is not finite gets
    ``inf`` both ways."""
    import jax.numpy as jnp

    from sostiae_jax.batching import Problem, make_chunk, prepare
    from sostiae_jax.gauss_newton import linearise_step
    from sostiae_jax.objective import objective

    cases = [sj.make_case("1/(s+1)^3", ts, PO, "PID") for ts in (10.0, 4.0)]
    items = [prepare(Problem((case,)), sj.TuneOptions()) for case in cases]
    batch = make_chunk(items, 2).groups[0].report
    assert batch.spec.model_steps > 0
    theta = np.array([[[0.9, 0.5, 0.3], [1e300, 0.0, 0.0]]])  # the second: not finite
    lower = np.stack([item.lower for item in items])
    upper = np.full((2, 3), np.inf)
    args = (batch.arrays, jnp.asarray(theta), batch.spec, jnp.asarray(batch.weights), None)
    alone = np.asarray(objective(batch.arrays, jnp.asarray(theta), batch.spec))[0]
    f, step, _ = linearise_step(*args, lower, upper, newton=True, values_only=np.bool_(True))
    np.testing.assert_allclose(np.asarray(f), alone, rtol=1e-13)
    assert np.isfinite(f[0]) and f[1] == np.inf and np.all(np.asarray(step) == 0.0)
    on = np.bool_(False)
    f_on, step_on, _ = linearise_step(*args, lower, upper, newton=True, values_only=on)
    f_plain, step_plain, _ = linearise_step(*args, lower, upper, newton=True)
    np.testing.assert_array_equal(np.asarray(f_on), np.asarray(f_plain))
    np.testing.assert_allclose(np.asarray(step_on), np.asarray(step_plain), rtol=1e-12)
    assert float(f_on[0]) == float(f[0]) and np.any(np.asarray(step_on)[0] != 0.0)
    # on the search grid: the objective at theta and three other points given, a zero step
    search = make_chunk(items, 2).groups[0].search
    others = np.array([[[[0.5, 0.1, 0.0], [1.0, 1.0, 1.0]]], [[[2.0, 0.0, 0.2], [0.1, 0.2, 0.3]]]])
    others = np.concatenate([others, others[:1] * 1.5])  # (3, 1, 2, 3)
    args = (search.arrays, jnp.asarray(theta[:, :1].repeat(2, 1)), search.spec)
    args += (jnp.asarray(search.weights), None, lower, upper)
    f, step, values = linearise_step(*args, values_only=np.bool_(True), shifted=others)
    points = np.concatenate([theta[:, :1].repeat(2, 1), others.reshape(3, 2, 3)])  # (4, 2, 3)
    expected = np.asarray(objective(search.arrays, jnp.asarray(points), search.spec))
    np.testing.assert_allclose(np.asarray(values), expected, rtol=1e-13)
    assert np.all(np.asarray(step) == 0.0) and float(f[0]) == float(values[0, 0])


def test_model_chain_links_the_samples_of_each_time_block_only():
    from sostiae_jax.gauss_newton import model_chain
    from sostiae_jax.objective import KernelSpec

    spec = KernelSpec("lanes", 100, use_load=True, use_freq=True, use_noise=True)
    chain = model_chain(spec, 2 * 5 + 2 * 3 + 1, 3)  # 5 samples x 2 time blocks, 3 frequencies
    expected = [True] * 4 + [False] + [True] * 4 + [False] * 7
    assert chain.tolist() == expected


_NO_SCIPY = r"""
import json, sys
import jax.numpy as jnp
import numpy as np
import sostiae_jax as sj
from sostiae_jax.batching import Problem, make_chunk, prepare
from sostiae_jax.gauss_newton import linearise_step

case = sj.make_case("1/(s+1)^3", 10.0, 10.0, "PID")
item = prepare(Problem((case,)), sj.TuneOptions())
batch = make_chunk([item], 1).groups[0].report
args = (batch.arrays, jnp.asarray([[[0.9, 0.5, 0.0]]]), batch.spec, jnp.asarray(batch.weights))
texts = [
    linearise_step.lower(*args, None, item.lower[None], item.upper[None], newton=newton).as_text()
    for newton in (False, True)
]
print(json.dumps({
    "custom_calls": sum(text.count("custom_call") for text in texts),
    "scipy": sorted(name for name in sys.modules if name.split(".")[0] == "scipy"),
}))
"""


def test_the_search_needs_no_library_kernels_and_no_scipy():
    """The plants' realisation and the Gauss-Newton steps' programs (the 3 x 3 solves in
    closed form) call no LAPACK kernel: jaxlib's import them through ``scipy.linalg``, which
    costs a command-line run 0.12-0.19 s. In a fresh process, nothing imports scipy."""
    import json
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _NO_SCIPY], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    found = json.loads(done.stdout.strip().splitlines()[-1])
    assert found == {"custom_calls": 0, "scipy": []}
