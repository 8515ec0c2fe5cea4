"""The search strategy: optimality against an independent SciPy global search, on loops whose
fast dynamics a coarse grid cannot see (issue: a lightly damped pair with a short dead time, an
unstable FOPDT, integrating and delay-dominant plants), and behaviour that must not regress."""

import numpy as np
import pytest
from reference import scipy_minimum, search_objective

import sostiae_jax as sj
from sostiae_jax.search import start_points

# (plant, Ts, PO, structure, Tf): one of each kind the issue names
STRESS = [
    ("exp(-0.1*s)/(s^2+0.1*s+1)", 12.0, 2.0, "PIDF", 0.1),  # zeta 0.05, short dead time
    ("exp(-0.2*s)/(s^2+0.4*s+1)", 8.0, 2.0, "PID", None),  # zeta 0.2
    ("exp(-0.2*s)/(s-1)", 4.0, 10.0, "PIDF", 0.05),  # unstable FOPDT, L = T/5
    ("exp(-0.5*s)/(s*(s+1))", 10.0, 5.0, "PIDF", 0.1),  # integrating with dead time
    ("exp(-5*s)/(s+1)", 30.0, 2.0, "PI", None),  # delay-dominant, L/T = 5
]


@pytest.fixture(scope="module")
def stress():
    cases = [sj.make_case(p, ts, po, s, tf=tf) for p, ts, po, s, tf in STRESS]
    return cases, sj.tune_cases(cases)


@pytest.mark.parametrize("index", range(len(STRESS)), ids=[s[0] for s in STRESS])
def test_stress_family_reaches_the_scipy_optimum(stress, index):
    cases, results = stress
    case, result = cases[index], results[index]
    reference, _ = scipy_minimum(case)
    evaluate, _, _ = search_objective(case)
    ours = evaluate(np.array([[result.kp, result.ki, result.kd]]))[0]
    assert result.stable and result.status == sj.Status.SUCCESSFUL
    assert ours == pytest.approx(result.objective, rel=1e-9)  # no penalty here: the same value
    assert ours <= 1.02 * reference, f"{ours:.5f} vs SciPy {reference:.5f}"


def test_two_dof_pid_reaches_the_gain_cap_it_runs_off_to():
    # with b < 1 and c = 0 the optimum runs off to large gains (DESIGN-NOTES): the search must
    # follow it to the cap and say so, not stop 5 % short in a basin that looks "successful"
    case = sj.make_case("1/(s+1)^3", 2.5, 1.0, "PID", setpoint_weight=0.5, derivative_weight=0.0)
    result = sj.tune_cases([case])[0]
    reference, _ = scipy_minimum(case)
    assert result.objective <= 1.02 * reference
    assert result.status == sj.Status.GAIN_AT_UPPER_BOUND


def test_more_starts_do_not_make_it_worse(stress):
    cases, results = stress
    case = cases[0]  # the resonant pair: more starts used to lose the optimum
    wider = sj.tune_cases([case], sj.TuneOptions(starts=128, refine=8))[0]
    assert wider.objective <= results[0].objective * (1.0 + 1e-4)


def test_starts_are_seeded_and_nested():
    options = sj.TuneOptions(starts=8, seed=3)
    first = start_points(options)
    assert np.all(first[0] == 0.0)  # the paper's zero start
    np.testing.assert_array_equal(start_points(options), first)
    more = start_points(sj.TuneOptions(starts=16, seed=3))
    np.testing.assert_array_equal(more[:8], first)  # more starts add points, keep these


def test_ms_limit_is_enforced_on_astroms_benchmark(paper_numbers):
    # unconstrained, Ts = 8.12 s and PO = 8.8 % give Astrom's published PI gains (Ms 1.69);
    # with ms_max = 1.6 the tuner trades a little IAE for Ms <= 1.6 (within 1 %)
    astrom = paper_numbers["astrom_comparison_pi_on_1_over_(s+1)^3"]["rows"][0]
    free = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI")
    assert free.kp == pytest.approx(astrom["kp"], rel=0.01)
    assert free.ki == pytest.approx(astrom["ki"], rel=0.01)
    assert free.ms > 1.6
    limited = sj.tune("1/(s+1)^3", 8.12, 8.8, "PI", ms_max=1.6)
    assert limited.ms <= 1.6 * 1.01 and limited.status == sj.Status.SUCCESSFUL
    assert limited.iae < 1.05 * free.iae
    w = np.logspace(-3, 3, 100001)
    s = 1j * w
    loop = (limited.kp + limited.ki / s) / (s + 1) ** 3
    assert np.max(np.abs(1 / (1 + loop))) <= 1.6 * 1.01


def test_pack_tiles_cuts_the_lanes_and_pads_the_last_tile_with_the_first_lane():
    from sostiae_jax.search import pack_tiles

    np.testing.assert_array_equal(
        pack_tiles(np.array([3, 5, 8, 9, 12]), 2), [[3, 5], [8, 9], [12, 3]]
    )
    np.testing.assert_array_equal(pack_tiles(np.arange(4), 4), [[0, 1, 2, 3]])
    np.testing.assert_array_equal(pack_tiles(np.array([7]), 3), [[7, 7, 7]])


def test_point_blocks_bound_the_lanes_per_call_and_spread_the_points():
    from sostiae_jax.search import OBJECTIVE_LANES, point_blocks

    assert point_blocks(64, 288) == (10, 7)  # 7 x 288 = 2016 lanes per call, 70 points
    assert point_blocks(3, 288) == (1, 3) and point_blocks(64, 16) == (1, 64)
    assert point_blocks(64, 10 * OBJECTIVE_LANES) == (64, 1)  # at least one point per call
    for points in (1, 3, 17, 64):
        for lanes in (1, 8, 288, 4096):
            calls, per_call = point_blocks(points, lanes)
            assert calls * per_call >= points > (calls - 1) * per_call
            assert per_call * lanes <= OBJECTIVE_LANES or per_call == 1


def test_objective_values_in_blocks_of_points_change_no_result(monkeypatch):
    import sostiae_jax.search as search

    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    whole = sj.tune_batch(plants, ts=2.5, po=1.0)  # 64 screened points x 4 lanes: one call
    monkeypatch.setattr(search, "OBJECTIVE_LANES", 12)  # 3 points per call, the last padded
    blocks = sj.tune_batch(plants, ts=2.5, po=1.0)
    for key in ("kp", "ki", "kd", "objective"):
        np.testing.assert_array_equal(getattr(blocks, key), getattr(whole, key))


@pytest.mark.parametrize("layout", ["whole", "tiles"])
def test_the_polish_program_ranks_as_the_objective_program_would(monkeypatch, layout):
    # on the reporting grid of loops without dead time the ranking's values come from the
    # polish's own program (its objective alone), in the polish's layout: they are the
    # objective program's, to rounding, for every point and problem (padding included)
    import sostiae_jax.search as search
    from sostiae_jax.batching import Problem, make_chunk, prepare

    if layout == "tiles":
        monkeypatch.setattr(search, "WHOLE_LANES", 0)
        monkeypatch.setattr(search, "POLISH_TILE", 2)
    options = sj.TuneOptions()
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    items = [prepare(Problem((sj.make_case(p, 2.5, 1.0),)), options) for p in plants]
    chunk = make_chunk(items, options.chunk_size)
    assert search.polish_ranks(chunk, options) and chunk.size == 4
    rng = np.random.default_rng(1)
    theta = np.clip(rng.uniform(0.0, 3.0, size=(3, chunk.size, 3)), chunk.lower, chunk.upper)
    tiles: dict = {}
    ranked = search.report_values(chunk, options, theta, tiles)
    expected = search.objective_values(chunk, "report", theta)
    assert ranked.shape == (3, 4) and np.all(np.isfinite(ranked))
    np.testing.assert_allclose(ranked, expected, rtol=1e-12)
    # tiles of the same problems are placed once (3 points x 4 problems in tiles of 2: 2 sets)
    assert len(tiles) == (2 if layout == "tiles" else 0)
    assert not search.polish_ranks(chunk, sj.TuneOptions(polish_iterations=0))


@pytest.mark.parametrize("layout", ["whole", "tiles"])
def test_the_refinement_program_screens_as_the_objective_program_would(monkeypatch, layout):
    # where the refinement runs in tiles, the screen's values on the search grid come from its
    # own program (four points per lane and call, in the slots of its forward differences):
    # they are the objective program's, to rounding; 10 points: the last call padded. A chunk
    # that runs whole is screened by the objective's program itself
    import sostiae_jax.search as search
    from sostiae_jax.batching import Problem, make_chunk, prepare

    shapes, values = _recorded_steps(monkeypatch)
    if layout == "tiles":
        monkeypatch.setattr(search, "WHOLE_LANES", 0)
        monkeypatch.setattr(search, "REFINE_TILE", 3)  # 2 tiles of the 4 problems
    options = sj.TuneOptions()
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    items = [prepare(Problem((sj.make_case(p, 2.5, 1.0),)), options) for p in plants]
    chunk = make_chunk(items, options.chunk_size)
    rng = np.random.default_rng(2)
    points = np.clip(rng.uniform(0.0, 3.0, size=(10, chunk.size, 3)), chunk.lower, chunk.upper)
    screened = search.search_values(chunk, options, points)
    expected = search.objective_values(chunk, "search", points)
    assert screened.shape == (10, 4) and np.all(np.isfinite(screened))
    np.testing.assert_allclose(screened, expected, rtol=1e-12)
    # 3 calls (4 points each) per tile of 3 lanes; none whole
    assert values == ([(False, (1, 3, 3))] * 6 if layout == "tiles" else []) and not shapes


def test_a_tile_of_the_same_problems_reuses_its_placed_arrays():
    import sostiae_jax.search as search
    from sostiae_jax.batching import Problem, make_chunk, prepare

    options = sj.TuneOptions()
    plants = ("1/(s+1)", "1/(s+2)")
    items = [prepare(Problem((sj.make_case(p, 2.5, 1.0),)), options) for p in plants]
    chunk = make_chunk(items, options.chunk_size)
    batch = chunk.groups[0].report
    lower, upper = np.tile(chunk.lower, (2, 1)), np.tile(chunk.upper, (2, 1))
    cache: dict = {}
    first = search._Tile(batch, np.array([0, 1]), chunk.size, lower, upper, cache)
    again = search._Tile(batch, np.array([2, 3]), chunk.size, lower, upper, cache)  # point 1
    other = search._Tile(batch, np.array([1, 0]), chunk.size, lower, upper, cache)
    assert again.arrays is first.arrays and again.lower is first.lower
    assert other.arrays is not first.arrays and len(cache) == 2
    np.testing.assert_array_equal(np.asarray(other.lower), lower[[1, 0]])
    np.testing.assert_array_equal(np.asarray(again.lanes), [2, 3])


def _recorded_steps(monkeypatch) -> tuple[list, list]:
    """``(newton, theta shape)`` of every ``linearise_step`` call the search makes from now:
    the Gauss-Newton evaluations, and the calls for values alone (``values_only``: the screen
    on the search grid, ``search.search_values``, and the ranking on the reporting grid,
    ``search.report_values``)."""
    import sostiae_jax.search as search

    shapes, values = [], []
    original = search.linearise_step

    def recording(arrays, theta, spec, *args, newton=False, **kwargs):
        (values if kwargs.get("values_only") else shapes).append((newton, theta.shape))
        return original(arrays, theta, spec, *args, newton=newton, **kwargs)

    monkeypatch.setattr(search, "linearise_step", recording)
    return shapes, values


def test_chunks_of_at_most_whole_lanes_run_whole(monkeypatch):
    # a batch of 64 lanes would take two polish tiles of 48: it runs whole
    import sostiae_jax.search as search

    shapes, values = _recorded_steps(monkeypatch)
    monkeypatch.setattr(search, "WHOLE_LANES", 4)
    monkeypatch.setattr(search, "POLISH_TILE", 3)  # 4 lanes: at most WHOLE_LANES
    sj.tune_batch([([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])], ts=2.5, po=1.0)
    assert (True, (1, 4, 3)) in shapes and (True, (1, 3, 3)) not in shapes
    # the polish's program ranks the 3 refined candidates, one point at a time, whole (the
    # screen of a chunk that runs whole: by the objective's program, search.search_values)
    assert values == [(True, (1, 4, 3))] * 3


def test_tiles_change_no_result_and_run_one_program_per_grid(monkeypatch):
    # a chunk longer than a tile runs in tiles of one shape, packed anew as lanes converge;
    # lanes are independent, so the results are those of evaluating the chunk whole, up to the
    # rounding of the polish's float32 model (its sums over rows are vectorised by the batch's
    # shape): measured 0 for the refinement's tiles, 2.7e-8 relative in the objective and
    # 1.4e-6 in the gains for the polish's, within its convergence tolerance
    import sostiae_jax.search as search

    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    monkeypatch.setattr(search, "REFINE_TILE", 10**6)  # whole chunks
    monkeypatch.setattr(search, "POLISH_TILE", 10**6)
    whole = sj.tune_batch(plants, ts=2.5, po=1.0)
    shapes, values = _recorded_steps(monkeypatch)
    evaluations = []
    solver = search.projected_gauss_newton

    def counting(evaluate, *args, **kwargs):
        def counted(flat, active):
            evaluations.append(len(shapes))
            return evaluate(flat, active)

        return solver(counted, *args, **kwargs)

    monkeypatch.setattr(search, "projected_gauss_newton", counting)
    monkeypatch.setattr(search, "WHOLE_LANES", 0)
    # the batch of 4 problems has one padding problem, left out of the tiles: 3 points x 3
    # lanes in tiles of 5 (2 tiles, then fewer), then 3 lanes in tiles of 2 (2, then 1)
    monkeypatch.setattr(search, "REFINE_TILE", 5)
    monkeypatch.setattr(search, "POLISH_TILE", 2)
    tiled = sj.tune_batch(plants, ts=2.5, po=1.0)
    assert set(shapes) == {(False, (1, 5, 3)), (True, (1, 2, 3))}
    # the refinement's tiles screen the 64 starts of the 4 problems (padding included) 4 at a
    # time, the polish's rank the 3 refined candidates
    assert values == [(False, (1, 5, 3))] * 16 + [(True, (1, 2, 3))] * 6
    calls = np.diff(evaluations + [len(shapes)])  # tiles evaluated per evaluation
    polish = [count for count, start in zip(calls, evaluations, strict=True) if shapes[start][0]]
    assert calls[0] == 2 and set(calls) <= {1, 2}  # never the padding problem's lanes
    assert polish[0] == 2 and polish[-1] == 1  # packed anew
    for key in ("kp", "ki", "kd"):
        np.testing.assert_allclose(getattr(tiled, key), getattr(whole, key), rtol=2e-5, atol=1e-9)
    np.testing.assert_allclose(tiled.objective, whole.objective, rtol=2e-7)


def test_tiles_on_threads_give_the_results_of_one_thread(monkeypatch):
    # the tiles of an evaluation run on search.TILE_THREADS threads (XLA's CPU client runs one
    # thread's calls one after another): each tile is the same computation on any thread
    import threading

    import sostiae_jax.search as search

    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    monkeypatch.setattr(search, "WHOLE_LANES", 0)
    monkeypatch.setattr(search, "REFINE_TILE", 5)  # the shapes of the test above
    monkeypatch.setattr(search, "POLISH_TILE", 2)
    monkeypatch.setattr(search, "TILE_THREADS", 1)
    one = sj.tune_batch(plants, ts=2.5, po=1.0)
    ran_on = []
    original = search.linearise_step

    def recording(*args, **kwargs):
        ran_on.append(threading.current_thread() is threading.main_thread())
        return original(*args, **kwargs)

    monkeypatch.setattr(search, "linearise_step", recording)
    monkeypatch.setattr(search, "TILE_THREADS", 2)
    two = sj.tune_batch(plants, ts=2.5, po=1.0)
    assert False in ran_on and True in ran_on  # tiles on the pool, a lone tile on the caller
    assert [r.to_dict() for r in two] == [r.to_dict() for r in one]
    np.testing.assert_array_equal(two.kp, one.kp)


@pytest.mark.parametrize("kind", ["delay", "sampled"])
def test_tiles_of_dead_time_and_sampled_chunks_change_no_result(monkeypatch, kind):
    # the tiles gather every array of the chunk's kernel (delay line, controller period)
    import sostiae_jax.search as search

    extra = {"delay": 0.3} if kind == "delay" else {"sample_time": 0.1}
    cases = [
        sj.make_case(plant, ts, 2.0, "PI", **extra)
        for plant, ts in ((([1], [1, 1]), 3.0), (([1], [1, 2, 1]), 4.0), (([2], [1, 3, 2]), 5.0))
    ]
    monkeypatch.setattr(search, "REFINE_TILE", 10**6)
    monkeypatch.setattr(search, "POLISH_TILE", 10**6)
    whole = sj.tune_cases(cases)
    monkeypatch.setattr(search, "WHOLE_LANES", 0)
    monkeypatch.setattr(search, "REFINE_TILE", 5)
    monkeypatch.setattr(search, "POLISH_TILE", 3)
    tiled = sj.tune_cases(cases)
    for key in ("kp", "ki"):
        np.testing.assert_allclose(getattr(tiled, key), getattr(whole, key), rtol=2e-5, atol=1e-9)
    np.testing.assert_allclose(tiled.objective, whole.objective, rtol=2e-7)
    assert all(r.stable for r in tiled)


@pytest.mark.parametrize("layout", ["whole", "tiles", "robust"])
def test_warming_the_later_stages_readies_the_programs_they_call(monkeypatch, layout):
    # the runner warms a chunk's reporting-grid programs on another thread while its search
    # grid's stages run (runner.COMPILE_AHEAD): each program it warms must be one that the
    # ranking, the polish or the report then calls, and every one of theirs must be warmed
    from sostiae_jax import _setup, report, runner
    from sostiae_jax import search as search_module
    from sostiae_jax.batching import Problem, make_chunk, prepare

    warmed, called = [], []
    real_warm, real_call = _setup._Program.warm, _setup._Program.__call__

    def warm(self, *args, **kwargs):
        key = self._key(args, kwargs)[0]
        warmed.append((self._name, key))
        real_warm(self, *args, **kwargs)
        assert key in self._loaded or key in self._warmed  # ready for the stage's call

    def call(self, *args, **kwargs):
        try:
            called.append((self._name, self._key(args, kwargs)[0]))
        except AttributeError:  # a call under a trace (inside another program)
            pass
        return real_call(self, *args, **kwargs)

    monkeypatch.setattr(_setup._Program, "warm", warm)
    monkeypatch.setattr(_setup._Program, "__call__", call)
    monkeypatch.setattr(runner, "COMPILE_AHEAD", False)  # warmed below, on this thread
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    if layout == "tiles":  # the shapes of the tests above
        monkeypatch.setattr(search_module, "WHOLE_LANES", 0)
        monkeypatch.setattr(search_module, "REFINE_TILE", 5)
        monkeypatch.setattr(search_module, "POLISH_TILE", 2)
    if layout == "robust":
        # test_robust's gain family (its shapes): three members per problem
        family = sj.plant_family("k/(s+1)^3", points=3, k=(0.7, 1.4))
        members = tuple(sj.make_case(p, 4.0, 5.0, "PID") for p in family)
        problems = [Problem(members, "max", (1 / 3,) * 3)]
        options = sj.TuneOptions()
    else:
        problems = [Problem((sj.make_case(plant, 2.5, 1.0),)) for plant in plants]
        options = sj.TuneOptions()
    chunk = make_chunk([prepare(problem, options) for problem in problems], options.chunk_size)
    for step in search_module.later_warm_ups(chunk, options) + report.report_warm_ups(chunk):
        step()
    ahead = set(warmed)
    # (without members, the polish's program ranks the candidates too: search.report_values)
    assert {name.rsplit(".", 1)[1] for name, _ in ahead} == (
        {"objective", "linearise", "simulate_runs"}
        if layout == "robust"
        else {"linearise_step", "simulate_runs"}
    )
    called.clear()
    search_module.search_chunk(chunk, options)
    searched = set(called)
    report.report_chunk(chunk, search_module.search_chunk(chunk, options), options)
    assert ahead <= set(called)
    # the reporting grid's programs are all warmed: those the search calls and the report's
    specs = [group.report.spec for group in chunk.groups]
    reporting = {
        (name, key)
        for name, key in set(called)
        if any(value in specs for _, value in key[2]) or name.endswith("simulate_runs")
    }
    assert reporting <= ahead and searched - reporting  # (and the search grid's are not)
