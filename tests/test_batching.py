"""sostiae_jax.batching: the padding rules, how plan_chunks cuts and orders chunks, and that a
lane's result does not depend on the batch it is tuned in.

Everything but the last test is host-side (arrays are built, nothing is compiled)."""

import math
import threading
import time

import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax import batching
from sostiae_jax.batching import (
    DEFAULT_UPPER_THETA,
    Problem,
    make_chunk,
    plan_chunks,
    prepare,
    target_on,
)

OPTIONS = sj.TuneOptions()


def _prepared(*cases):
    return [prepare(Problem((case,)), OPTIONS) for case in cases]


def _case(plant="1/(s+1)^3", ts=2.5, po=1.0, structure="PID", **kwargs):
    return sj.make_case(plant, ts, po, structure, **kwargs)


@pytest.mark.parametrize("count, size", [(1, 1), (2, 2), (3, 4), (4, 4), (5, 8), (8, 8)])
def test_problems_are_padded_to_a_power_of_two_with_copies_of_the_first(count, size):
    plants = ["1/(s+1)", "1/(s+1)^2", "1/(s+1)^3", "1/(s+2)^2", "1/(s+3)", "1/(s+1)^4"]
    items = _prepared(*(_case(plants[i % len(plants)], ts=2.5 + i) for i in range(count)))
    chunk = make_chunk(items, 256)
    assert chunk.size == size and chunk.items == items
    (group,) = chunk.groups
    assert [p for p, _ in group.slots] == list(range(size))
    for pad in range(count, size):
        np.testing.assert_array_equal(chunk.scale[pad], chunk.scale[0])
        np.testing.assert_array_equal(chunk.upper[pad], chunk.upper[0])
        assert group.members[pad].case is items[0].problem.lead
    assert group.report.arrays.target.shape[0] == size


def test_a_chunk_is_at_most_the_power_of_two_of_chunk_size():
    items = _prepared(*(_case(ts=2.5 + i) for i in range(3)))
    assert make_chunk(items[:2], 2).size == 2
    assert make_chunk(items, 4).size == 4


@pytest.mark.parametrize(
    "orders, padded", [((1,), 1), ((1, 3), 3), ((3, 4), 4), ((2, 5), 8), ((8,), 8), ((9,), 12)]
)
def test_plant_order_is_the_highest_up_to_4_then_a_multiple_of_four_with_decoupled_states(
    orders, padded
):
    items = _prepared(*(_case(f"1/(s+1)^{n}", ts=2.5 * n) for n in orders))
    (group,) = make_chunk(items, 256).groups
    plant = group.search.arrays.lanes.plant
    assert plant.a.shape[1:] == (padded, padded)
    for lane, member in enumerate(group.members):
        n = member.case.plant.order
        a, b, c = (np.asarray(x[lane]) for x in (plant.a, plant.b, plant.c))
        np.testing.assert_array_equal(a[:n, :n], member.case.plant.a)
        np.testing.assert_array_equal(a[n:, n:], -np.eye(padded - n))  # stable, decoupled
        assert not a[:n, n:].any() and not a[n:, :n].any()
        assert not b[n:].any() and not c[n:].any()


@pytest.mark.parametrize("ts", [[2.5], [2.5, 4.0], [1.0, 7.3, 20.0]])
def test_grids_are_padded_to_64_and_256_steps_with_zero_weights_beyond(ts):
    items = _prepared(*(_case(ts=t) for t in ts))
    (group,) = make_chunk(items, 256).groups
    for role, step in (("search", 64), ("report", 256)):
        batch = group.batch(role)
        longest = max(getattr(m, role).n_steps for m in group.members)
        assert batch.spec.n_steps % step == 0
        assert longest <= batch.spec.n_steps < longest + step
        trapezoid = np.asarray(batch.arrays.trapezoid)
        target = np.asarray(batch.arrays.target)
        for lane, member in enumerate(group.members):
            grid = getattr(member, role)
            count = grid.n_steps + 1
            assert trapezoid[lane].sum() == pytest.approx(grid.horizon, rel=1e-12)
            assert not trapezoid[lane, count:].any() and not target[lane, count:].any()
            np.testing.assert_array_equal(target[lane, :count], target_on(member.case, grid))


def test_the_itae_weights_are_the_trapezoid_times_t():
    items = _prepared(_case(criterion="itae"), _case(criterion="iae", ts=3.0))
    (group,) = make_chunk(items, 256).groups
    arrays = group.report.arrays
    grid = group.members[0].report
    t = np.arange(arrays.weights.shape[1]) * grid.dt
    np.testing.assert_allclose(arrays.weights[0], arrays.trapezoid[0] * t, rtol=1e-15)
    np.testing.assert_array_equal(arrays.weights[1], arrays.trapezoid[1])


def test_the_delay_line_is_a_power_of_two():
    items = _prepared(
        _case("1/(s+1)^2", 6.0, 2.0, delay=0.5), _case("1/(s+1)^2", 6.0, 2.0, delay=1.37)
    )
    (group,) = make_chunk(items, 256).groups
    steps = max(m.report.delay_steps for m in group.members)
    ring = group.report.spec.ring
    assert ring == 2 ** math.ceil(math.log2(steps + 2)) and group.report.spec.kind == "delay"


def test_default_bounds_and_the_pi_derivative():
    (pi, pid) = _prepared(_case(structure="PI"), _case(upper=(10, 5, 3)))
    np.testing.assert_array_equal(pi.lower, 0.0)
    np.testing.assert_array_equal(pi.upper, [DEFAULT_UPPER_THETA, DEFAULT_UPPER_THETA, 0.0])
    np.testing.assert_allclose(pid.upper * pid.scale, [10, 5, 3], rtol=1e-15)


def test_the_kernel_spec_has_only_the_blocks_a_chunk_uses():
    plain, loaded, limited = _prepared(
        _case(),
        _case(load_weight=1.0),
        _case(structure="PIDF", tf=0.1, mt_max=1.3, u_max=5.0, noise_max=20.0),
    )
    flags = [make_chunk([item], 1).groups[0].search.spec[5:9] for item in (plain, loaded, limited)]
    assert flags == [
        (False, False, False, False),
        (True, False, False, False),
        (False, True, True, True),
    ]


# --- plan_chunks ---------------------------------------------------------------------------------

MIXED = [
    _case(ts=8.0),  # 0 plain, long grid
    _case(ts=2.5),  # 1 plain, short grid
    _case(load_weight=1.0),  # 2 load block
    _case("1/(s+1)^2", 6.0, 2.0, delay=0.5),  # 3 dead time
    _case(sample_time=0.05),  # 4 sampled
    _case(ts=4.0),  # 5 plain, middle grid
    _case("1/((s-1)*(s+2))", 4.0, 5.0),  # 6 right-half-plane pole: a hard problem
    _case(ts=3.0, load_weight=2.0),  # 7 load block
    _case(sample_time=0.1),  # 8 sampled, another period: another simulator
    _case(ts=1.0),  # 9 plain, shortest grid
]


def test_plan_chunks_groups_by_key_and_orders_by_grid_length():
    prepared = _prepared(*MIXED)
    chunks = plan_chunks(prepared, 256)
    assert sorted(i for chunk in chunks for i in chunk) == list(range(len(MIXED)))
    assert [sorted(chunk) for chunk in chunks] == [[0, 1, 5, 9], [2, 7], [3], [4], [6], [8]]
    for chunk in chunks:
        assert len({prepared[i].key for i in chunk}) == 1
        steps = [prepared[i].members[0].report.n_steps for i in chunk]
        assert steps == sorted(steps)
    assert chunks[0] == [9, 1, 5, 0]  # Ts 1, 2.5, 4, 8
    assert prepared[6].hard and not prepared[1].hard


def test_plan_chunks_cuts_at_chunk_size_and_shares_out_between_workers():
    prepared = _prepared(*(_case(ts=1.0 + 0.5 * i) for i in range(10)))
    assert [len(c) for c in plan_chunks(prepared, 4)] == [4, 4, 2]
    assert [len(c) for c in plan_chunks(prepared, 256, workers=3)] == [4, 4, 2]
    assert [len(c) for c in plan_chunks(prepared, 2, workers=3)] == [2] * 5
    assert [c for chunk in plan_chunks(prepared, 4) for c in chunk] == list(range(10))


# --- a lane's result does not depend on its batch ------------------------------------------------

ALONE = _case(criterion="itae", name="alone")
OTHERS = [
    _case("1/(s+1)^5", 5.0, 2.0, "PI", name="order 5"),  # plant padded to 8 states, longer grid
    _case("1/(s^2+0.2*s+1)", 4.0, 5.0, "PIDF", tf=0.1, name="resonant"),  # finer search grid
    _case("2/(3*s+1)", 1.0, 10.0, "PI", criterion="ise", setpoint_weight=0.5, name="fast"),
]


def test_a_lane_is_independent_of_its_batch():
    options = sj.TuneOptions()  # alone, the shapes of tune() on one case (compiled once)
    alone = sj.tune_cases([ALONE], options)[0]
    batch = sj.tune_cases(OTHERS[:2] + [ALONE] + OTHERS[2:], options)
    assert [r.plant.name for r in batch] == ["order 5", "resonant", "alone", "fast"]
    within = batch[2]
    assert within.objective == pytest.approx(alone.objective, rel=1e-9)
    for key in ("kp", "ki", "kd"):
        assert getattr(within, key) == pytest.approx(getattr(alone, key), rel=1e-6)
    assert within.status == alone.status == sj.Status.SUCCESSFUL
    np.testing.assert_allclose(within.y, alone.y, rtol=0, atol=1e-9)


@pytest.mark.parametrize("delay, order", [(0.5, 8), (2.0, 3), (1e-3, 8), (7.0, 1)])
def test_pade_is_python_controls(delay, order):
    import control

    from sostiae_jax.batching import pade

    num, den = pade(delay, order)
    expected_num, expected_den = control.pade(delay, order)
    np.testing.assert_allclose(num, expected_num, rtol=1e-12)
    np.testing.assert_allclose(den, expected_den, rtol=1e-12)


@pytest.mark.parametrize(
    "count, size",
    [
        (1, 1),
        (3, 4),
        (5, 8),
        (9, 16),
        (18, 24),
        (41, 48),
        (64, 64),
        (65, 96),
        (200, 224),
        (264, 288),
        (512, 512),
    ],
)
def test_batch_sizes_are_powers_of_two_to_8_multiples_of_8_to_64_then_of_32(count, size):
    from sostiae_jax.batching import _batch_size

    assert _batch_size(count) == size


def test_the_reporting_batch_is_built_once_when_first_asked_for(monkeypatch):
    # make_chunk builds the search grid's batch; the reporting grid's is built by the first
    # thread that asks (the runner's compile-ahead thread), once, whoever else asks meanwhile
    built = []
    original = batching._grid_batch

    def slow(members, scales, role, key):
        built.append(role)
        if role == "report":
            time.sleep(0.2)  # so that the second thread asks while the first builds
        return original(members, scales, role, key)

    monkeypatch.setattr(batching, "_grid_batch", slow)
    cases = [_case(), _case(ts=4.0)]
    chunk = make_chunk(_prepared(*cases), 8)
    assert built == ["search"]
    group = chunk.groups[0]
    seen = []
    threads = [threading.Thread(target=lambda: seen.append(group.report)) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert built == ["search", "report"]
    assert seen[0] is seen[1] is group.batch("report") is group.report
    target = np.asarray(group.report.arrays.target)
    for lane, member in enumerate(group.members[: len(cases)]):
        count = member.report.n_steps + 1
        np.testing.assert_array_equal(target[lane, :count], target_on(member.case, member.report))
        assert not np.any(target[lane, count:])
