"""The reporting grid (paper section 3.2) and the search grid, against the documented rules."""

import math

import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax import batching, grid
from sostiae_jax.grid import Grid, reporting_grid, resolving_step, search_grid


def _whole(x, tol=1e-9):
    return abs(x - round(x)) < tol * max(1.0, abs(x))


@pytest.mark.parametrize(
    "horizon, dt, n_steps",
    [
        (12.5, 0.01, 1250),  # the paper's grid: 5 Ts with Ts = 2.5
        (5.0, 0.01, 500),  # exactly the lower limit
        (4.0, 0.008, 500),  # fewer than 500 steps: dt = T/500
        (1.0, 0.002, 500),
        (200.0, 0.01, 20000),  # exactly the upper limit
        (300.0, 0.015, 20000),  # more than 20000 steps: dt = T/20000
        (1e4, 0.5, 20000),
    ],
)
def test_reporting_grid_rules(horizon, dt, n_steps):
    g = reporting_grid(horizon)
    assert g.dt == pytest.approx(dt, rel=1e-12)
    assert g.n_steps == n_steps and g.delay_steps == 0 and g.substeps == 0
    assert g.horizon == pytest.approx(horizon, rel=1e-9)
    np.testing.assert_allclose(g.times, np.linspace(0.0, horizon, n_steps + 1), rtol=1e-12)


@pytest.mark.parametrize("horizon", [1.0, 12.5, 40.0])
@pytest.mark.parametrize("delay", [0.001, 0.005, 0.333, 0.5, 1.234, 2.0])
def test_reporting_grid_aligns_to_the_dead_time(horizon, delay):
    base = reporting_grid(horizon).dt
    g = reporting_grid(horizon, delay=delay)
    steps = delay / g.dt
    assert _whole(steps) and g.delay_steps == round(steps) >= 1
    assert g.dt <= base * (1 + 1e-12)
    # the shortest step that does it: one step more would exceed the base step
    assert g.delay_steps == max(1, math.ceil(delay / base - 1e-9))
    assert g.n_steps == math.floor(horizon / g.dt + 1e-9)
    assert g.horizon <= horizon + 1e-9 and g.horizon > horizon - g.dt


@pytest.mark.parametrize("horizon", [12.5, 300.0])
@pytest.mark.parametrize("sample_time, periods", [(0.007, 0), (0.025, 2), (0.1, 3), (0.3, 1)])
def test_reporting_grid_aligns_to_the_sample_time(horizon, sample_time, periods):
    base = reporting_grid(horizon).dt
    delay = periods * sample_time
    g = reporting_grid(horizon, delay=delay, sample_time=sample_time)
    assert _whole(sample_time / g.dt) and g.substeps == round(sample_time / g.dt) >= 1
    assert g.dt <= base * (1 + 1e-12)
    assert g.substeps == max(1, math.ceil(sample_time / base - 1e-9))
    assert g.delay_steps == periods * g.substeps  # the dead time in whole periods, in steps
    assert g.n_steps == math.floor(horizon / g.dt + 1e-9)


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"delay": 0.001}, "delay=0.001"),
        ({"sample_time": 0.001}, "sample_time=0.001"),
        ({"delay": 0.002, "sample_time": 0.001}, "sample_time=0.001"),
    ],
)
def test_a_grid_too_long_is_a_one_line_value_error(kwargs, named):
    with pytest.raises(ValueError) as error:
        reporting_grid(1000.0, **kwargs)
    message = str(error.value)
    assert message.startswith(named) and "\n" not in message
    assert str(grid.MAX_DELAY_ALIGNED_STEPS) in message
    # and make_case turns it down at the door (5 Ts = 1000 s)
    with pytest.raises(ValueError, match="^" + named.split("=")[0]):
        sj.make_case(([1], [1, 1]), 200.0, 1.0, "PI", **kwargs)


def test_a_long_but_allowed_alignment_is_accepted():
    g = reporting_grid(50.0, delay=0.001)  # 50000 steps, the limit
    assert g.n_steps == grid.MAX_DELAY_ALIGNED_STEPS and g.delay_steps == 1


def _poles(den):
    return np.roots(den)


@pytest.mark.parametrize("n", range(1, 7))
def test_the_papers_plants_need_no_resolving(n):
    plant = sj.as_plant(([1], np.poly(-np.ones(n))))
    assert resolving_step(plant.poles(), plant.zeros(), 0.0) == math.inf
    members = batching.prepare(
        batching.Problem((sj.make_case(plant, 2.5, 1.0),)), sj.TuneOptions()
    ).members
    steps = sj.TuneOptions().search_steps
    assert members[0].search == search_grid(12.5, steps)
    assert members[0].search.n_steps == steps
    assert members[0].report == Grid(0.01, 1250, 0, 0)


@pytest.mark.parametrize(
    "poles, zeros, delay, expected",
    [
        ([-1.0, -2.0, -30.0], [], 0.0, math.inf),  # stable real poles: ZOH is exact
        ([0.0, -1.0], [], 0.0, math.inf),  # an integrator
        (_poles([1, 1, 1]), [], 0.0, math.inf),  # damping 0.5: not lightly damped
        (_poles([1, 0.2, 1]), [], 0.0, 2 * math.pi / math.sqrt(0.99) / 16),  # damping 0.1
        (_poles([1, 0.58, 1]), [], 0.0, 2 * math.pi / math.sqrt(1 - 0.29**2) / 16),  # 0.29
        ([2.0, -1.0], [], 0.0, 1.0 / 2.0 / 6),  # unstable real pole: 6 steps per 1/p
        ([0.5 + 1j, 0.5 - 1j], [], 0.0, min(1.0 / 0.5 / 6, 2 * math.pi / 16)),
        ([-1.0], [0.5], 0.0, 1.0 / 0.5 / 6),  # right-half-plane zero
        ([-1.0], [-0.01], 0.0, math.inf),  # left-half-plane zero
        ([-1.0], [], 0.4, 0.1),  # a dead time: 4 steps
        (_poles([1, 0.2, 1]), [0.5], 0.05, 0.05 / 4),  # the finest wins
    ],
)
def test_resolving_step(poles, zeros, delay, expected):
    got = resolving_step(np.asarray(poles), np.asarray(zeros), delay)
    assert got == pytest.approx(expected, rel=1e-12)


def test_resolving_step_of_plants():
    light = sj.as_plant("1/(s^2 + 0.2*s + 1)")
    assert resolving_step(light.poles(), light.zeros(), 0.0) == pytest.approx(
        2 * math.pi / math.sqrt(0.99) / 16
    )
    nmp = sj.as_plant("(1 - 2*s)/(s+1)^3")
    assert resolving_step(nmp.poles(), nmp.zeros(), 0.0) == pytest.approx(1 / 0.5 / 6)
    unstable = sj.as_plant("1/((s - 2)*(s + 1))")
    assert resolving_step(unstable.poles(), unstable.zeros(), 0.0) == pytest.approx(1 / 12)


def test_search_grid_without_resolving_is_horizon_over_steps():
    assert search_grid(12.5, 250) == Grid(0.05, 250, 0, 0)
    assert search_grid(12.5, 250, resolve=0.06) == Grid(0.05, 250, 0, 0)  # coarser: ignored
    g = search_grid(12.5, 250, delay=0.3)
    assert _whole(0.3 / g.dt) and g.delay_steps == 6 and g.dt <= 0.05


@pytest.mark.parametrize(
    "horizon, resolve, dt",
    [
        (12.5, 0.02, 0.02),  # the plant's step
        (12.5, 1e-3, 0.01),  # never finer than the reporting grid
        (100.0, 1e-3, 100.0 / grid.MAX_SEARCH_STEPS),  # nor than the budget
        (1000.0, 0.6, 1000.0 / grid.MAX_SEARCH_STEPS),
        (1000.0, 2.0, 2.0),
    ],
)
def test_search_grid_is_finer_where_the_plant_asks(horizon, resolve, dt):
    g = search_grid(horizon, 250, resolve=resolve)
    assert g.dt == pytest.approx(dt, rel=1e-12)
    assert g.n_steps <= grid.MAX_SEARCH_STEPS
    assert g.n_steps <= reporting_grid(horizon).n_steps


@pytest.mark.parametrize("plant", ["1/(s^2 + 0.2*s + 1)", "(1 - 2*s)/(s+1)^3", "1/(s^2 - 1)"])
def test_prepare_refines_the_search_grid_of_hard_plants(plant):
    case = sj.make_case(plant, 40.0, 2.0, "PID")  # horizon 200 s: 0.8 s steps
    member = batching.prepare(batching.Problem((case,)), sj.TuneOptions()).members[0]
    p = case.plant
    resolve = resolving_step(p.poles(), p.zeros(), p.delay)
    assert member.search.dt == pytest.approx(max(resolve, 200.0 / grid.MAX_SEARCH_STEPS))
    assert member.search.n_steps > sj.TuneOptions().search_steps


def test_search_budget_holds_without_alignment():
    for horizon in (1.0, 12.5, 100.0, 1000.0, 1e4):
        for resolve in (1e-9, 1e-4, 1e-2, 0.3, 10.0, math.inf):
            for steps in (64, 250, 1500):
                g = search_grid(horizon, steps, resolve=resolve)
                assert g.n_steps <= max(grid.MAX_SEARCH_STEPS, steps) + 1
                assert g.n_steps <= max(reporting_grid(horizon).n_steps, steps) + 1


def test_search_grid_is_never_longer_than_the_reporting_grid():
    for horizon in (1.0, 12.5, 40.0):
        for sample_time in (None, 0.01, 0.1):
            for dead_time in (
                (0.0, 0.001, 0.1, 0.37) if sample_time is None else (0.0, 3 * sample_time)
            ):
                resolve = resolving_step(np.array([-1.0]), np.array([]), dead_time)
                report = reporting_grid(horizon, dead_time, sample_time)
                search = search_grid(horizon, 250, dead_time, sample_time, resolve)
                assert search.n_steps <= report.n_steps
                if dead_time:
                    assert _whole(dead_time / search.dt)
                if sample_time:
                    assert _whole(sample_time / search.dt)


def test_search_budget_holds_after_aligning_to_a_dead_time():
    # the aligned step is the nearest whole fraction of the dead time: within 1.5x the budget
    g = search_grid(100.0, 250, delay=0.1, resolve=resolving_step(np.array([-1.0]), [], 0.1))
    assert g.n_steps <= 1.5 * grid.MAX_SEARCH_STEPS and _whole(0.1 / g.dt)
    # a dead time shorter than horizon / budget sets the step itself
    g = search_grid(100.0, 250, delay=0.02, resolve=resolving_step(np.array([-1.0]), [], 0.02))
    assert g.dt == pytest.approx(0.02) and g.delay_steps == 1
