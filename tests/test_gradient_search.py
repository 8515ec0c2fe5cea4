"""The optax search (sostiae_jax.gradient_search): a custom objective reaches the Gauss-Newton
optimum of the same criterion, a non-finite objective stays in its own lane, the built-in
criteria by the reference kernels equal the default search's objective, and bad input is one
line that names the argument. Compiles cost seconds here: the tests share shapes and functions."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import sostiae_jax as sj
from sostiae_jax import gradient_search as gs
from sostiae_jax.batching import Problem, make_chunk, prepare
from sostiae_jax.objective import objective
from sostiae_jax.report import report_chunk

PAPER = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]


def iae(t, y, u, y_target):
    return jnp.trapezoid(jnp.abs(y_target - y), t)


#: ideal PID's u(0+) at the paper optima is 0.82, 1.91 and 2.87: NaN cuts off the third's
U0_LIMIT = 2.5


def iae_nan_above(t, y, u, y_target):
    return jnp.where(u[0] > U0_LIMIT, jnp.nan, iae(t, y, u, y_target))


def tune_custom(cases, options):
    """What the runner does with one chunk, keeping the search's outcome."""
    chunk = make_chunk([prepare(Problem((case,)), options) for case in cases], 256)
    outcome = gs.search_chunk_optax(chunk, options)
    return report_chunk(chunk, outcome, options), outcome


@pytest.fixture(scope="module")
def paper_cases():
    return [sj.make_case(plant, 2.5, 1.0, "PID") for plant in PAPER]


def test_custom_iae_reaches_the_gauss_newton_optimum(paper_cases, paper_batch):
    results, outcome = tune_custom(paper_cases, sj.TuneOptions(objective=iae))
    for ours, reference, value in zip(results, paper_batch, outcome.member_objective, strict=False):
        assert ours.stable and ours.status == sj.Status.SUCCESSFUL
        assert ours.objective <= 1.01 * reference.objective
        # the search reports fn at the returned gains: here the report's own IAE
        assert value[0] == pytest.approx(ours.objective, rel=1e-9)
        assert value[0] == pytest.approx(
            float(np.trapezoid(np.abs(ours.y_target - ours.y), ours.t))
        )


def test_tune_batch_takes_an_objective(paper_batch):
    batch = sj.tune_batch(PAPER, ts=2.5, po=1.0, objective=iae)  # the shapes above: no compile
    ratios = [ours.objective / ref.objective for ours, ref in zip(batch, paper_batch, strict=True)]
    assert max(ratios) <= 1.01 and all(batch.stable)


def test_a_non_finite_objective_does_not_poison_the_batch(paper_cases, paper_batch):
    results, outcome = tune_custom(paper_cases, sj.TuneOptions(objective=iae_nan_above))
    for ours, reference in zip(results[:2], paper_batch[:2], strict=True):  # optima below it
        assert ours.objective == pytest.approx(reference.objective, rel=1e-3)
    cut = results[2]  # its optimum is cut off: a finite value at a point below the limit
    assert cut.stable and np.isfinite(outcome.member_objective[2, 0])
    assert cut.u[0] <= U0_LIMIT and cut.objective > paper_batch[2].objective


def test_builtin_lane_objective_equals_the_default_search_objective():
    # every optional block at once: load, u, Ms/Mt and noise limits (a PIDF), and a dead time
    limits = {"load_weight": 0.5, "u_max": 3.0, "ms_max": 1.4, "mt_max": 1.2, "noise_max": 20.0}
    plants = ("1/(s+1)^3", "exp(-0.3*s)/(s+1)^2")
    cases = [sj.make_case(plant, 4.0, 2.0, "PIDF", tf=0.1, **limits) for plant in plants]
    options = sj.TuneOptions(method="optax")
    chunk = make_chunk([prepare(Problem((case,)), options) for case in cases], 2)
    search = gs._search(chunk, options)
    rng = np.random.default_rng(1)
    theta = rng.uniform(0.2, 3.0, size=(2, chunk.size, 3))
    ours, _ = gs._evaluate(search.parts, search.aggregate, jnp.asarray(theta), search.plan)
    for group in chunk.groups:
        problems = np.array([p for p, _ in group.slots])
        reference = objective(
            group.report.arrays, jnp.asarray(theta[:, problems]), group.report.spec
        )
        np.testing.assert_allclose(np.asarray(ours)[:, problems], reference, rtol=1e-9)
    # the search's gradient (reverse mode without the dead time, forward mode with it) against
    # central differences of the same objective
    modes = tuple(gs.GRADIENT_MODE[spec.kind] for spec in search.plan.specs)
    assert set(modes) == {"reverse", "forward"}
    run = jax.jit(gs._value_and_grad, static_argnames=("plan", "modes"))
    _, _, grad = run(
        search.parts, search.aggregate, jnp.asarray(theta), plan=search.plan, modes=modes
    )
    for i in range(3):
        step = np.zeros(3)
        step[i] = 1e-6
        up, _ = gs._evaluate(search.parts, search.aggregate, jnp.asarray(theta + step), search.plan)
        down, _ = gs._evaluate(
            search.parts, search.aggregate, jnp.asarray(theta - step), search.plan
        )
        expected = (np.asarray(up) - np.asarray(down)) / 2e-6
        np.testing.assert_allclose(np.asarray(grad)[..., i], expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"objective": 3.0}, "objective=3.0: pass a function"),
        ({"objective": lambda t, y, u, yt: float(y[0])}, "objective: fn.*cannot be traced"),
        ({"objective": lambda t, y, u, yt: object()}, "objective: fn.*cannot be traced"),
        ({"objective": lambda t, y, u, yt: "iae"}, "objective: fn.*cannot be traced"),
        ({"objective": lambda t, y, u, yt: y_target_gap(y, yt)}, "must return one scalar"),
        ({"objective": lambda t, y, u, yt: None}, "must return one scalar, got nothing"),
        ({"objective": lambda t, y, u, yt: jnp.sum(y > 0)}, "real floating-point scalar"),
        ({"objective": iae, "optimizer": "adam"}, "optimizer: str is not an optax"),
        ({"method": "optax", "optimizer": optax.adam}, "optimizer: function is not an optax"),
        ({"objective": iae, "steps": 0}, "steps=0: must be a positive integer"),
        ({"objective": iae, "steps": 2.5}, "steps=2.5: must be a positive integer"),
    ],
)
def test_bad_input_is_one_line_naming_the_argument(options, message):
    with pytest.raises(ValueError, match=message) as error:
        sj.tune(PAPER[0], 2.5, 1.0, **options)
    assert "\n" not in str(error.value)


def y_target_gap(y, y_target):
    return y_target - y  # a vector, not a scalar


def test_default_optimizer_is_cached_per_steps():
    assert gs.default_optimizer(200) is gs.default_optimizer(200)
    assert gs.default_optimizer(100) is not gs.default_optimizer(200)
