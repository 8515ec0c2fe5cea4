"""The runner: chunks in this process, on the package's own pool (``workers=N``) or on any
``concurrent.futures.Executor``; results in input order, ``on_chunk`` once per chunk, a user's
executor never shut down, a killed worker of the local pool replaced.

Every test tunes the same small shape (a third-order plant at Ts = 2.5 s, ``starts=4``,
``chunk_size=2``, so that one compiled program serves them all, here and in test_cluster.py).
With ``chunk_size=2`` and an even number of cases the chunks are the same for one process and
for two workers, so the results must be identical, not just close.
"""

import os
import signal
import threading
import time
import types
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from functools import partial

import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax import runner

SPECS = [("1/(s+1)^3", 1.0), ("1/(s+1)^3", 5.0), ("-1/(s+1)^3", 1.0), ("1/(s+1)^3", 10.0)]
CASES = [sj.make_case(plant, 2.5, po) for plant, po in SPECS]
OPTIONS = sj.TuneOptions(starts=4, chunk_size=2)
CHUNKS = [[0, 1], [2, 3]]


@pytest.fixture(scope="module")
def serial():
    return sj.tune_cases(CASES, OPTIONS, threads=1)


def assert_identical(batch, reference):
    assert [r.to_dict() for r in batch] == [r.to_dict() for r in reference]
    np.testing.assert_array_equal(batch.kp, reference.kp)
    assert [r.po for r in batch] == [c.po for c in CASES]  # in the order of the cases


def test_a_failing_case_is_a_status_not_an_error(serial):
    assert [r.status.label for r in serial] == [
        "successful",
        "successful",
        "zero_gains",
        "successful",
    ]


def test_threads_give_the_results_of_one_thread(serial, monkeypatch):
    ran = []
    real = runner.run_chunk

    def recording(items, options):
        ran.append(threading.current_thread().name)
        return real(items, options)

    monkeypatch.setattr(runner, "run_chunk", recording)
    seen = []
    batch = sj.tune_cases(
        CASES, OPTIONS, threads=2, on_chunk=lambda indices, results: seen.append(list(indices))
    )
    assert sorted(seen) == CHUNKS  # once per chunk
    assert len(ran) == 2 and all(name.startswith("sostiae-jax") for name in ran)
    assert_identical(batch, serial)
    assert not [t for t in threading.enumerate() if t.name.startswith("sostiae-jax")]


def test_on_threads_a_failing_chunk_keeps_what_the_other_finishes(serial, monkeypatch):
    """A chunk that raises: the chunk running beside it finishes and is handed over (with its
    results), then the error propagates, and no thread of the run is left."""
    real = runner.run_chunk
    started = threading.Event()

    def failing(items, options):
        if items[0].members[0].case.plant.num[-1] < 0:  # the chunk of -1/(s+1)^3
            assert started.wait(30)  # the other chunk is running
            raise RuntimeError("a chunk failed")
        started.set()
        return real(items, options)

    monkeypatch.setattr(runner, "run_chunk", failing)
    seen = []
    with pytest.raises(RuntimeError, match="a chunk failed"):
        sj.tune_cases(
            CASES,
            OPTIONS,
            threads=2,
            on_chunk=lambda indices, results: seen.append((list(indices), results)),
        )
    assert [indices for indices, _ in seen] == [CHUNKS[0]]
    assert [r.to_dict() for r in seen[0][1]] == [r.to_dict() for r in list(serial)[:2]]
    assert not [t for t in threading.enumerate() if t.name.startswith("sostiae-jax")]


def test_the_default_is_threads_in_this_process_up_to_the_cores(monkeypatch):
    assert runner._threads(None, 1, None) == min(runner.THREADS, os.cpu_count() or 1)
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert runner._threads(None, 1, None) == 1
    monkeypatch.setattr(os, "cpu_count", lambda: 64)
    assert runner._threads(None, 1, None) == runner.THREADS
    assert runner._threads(None, 2, None) == 1  # the workers' processes run one chunk each
    assert runner._threads(3, 1, None) == 3  # as asked


def test_many_small_chunks_run_one_more_at_once(monkeypatch):
    # more chunks than threads, none over SMALL_CHUNK problems: one more thread by default
    small = [[0, 1], [2, 3], [4, 5]]
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert runner._threads(None, 1, None, small) == 3
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert runner._threads(None, 1, None, small) == 2
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert runner._threads(None, 1, None, small[:2]) == 2  # no more chunks than threads
    big = [list(range(runner.SMALL_CHUNK + 1)), [0], [1]]
    assert runner._threads(None, 1, None, big) == 2  # a big chunk: the cores' worth only
    assert runner._threads(1, 1, None, small) == 1  # as asked
    assert runner._threads(None, 2, None, small) == 1  # the workers' processes: one each


def test_a_run_of_small_chunks_uses_the_extra_thread(serial, monkeypatch):
    # CHUNKS: two chunks of two; with one core's worth of threads, the run takes a second
    seen, ran = [], []
    real, real_chunk = runner._threads, runner.run_chunk

    def recording(*args):
        seen.append(real(*args))
        return seen[-1]

    def chunk_recording(items, options):
        ran.append(threading.current_thread().name)
        return real_chunk(items, options)

    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    monkeypatch.setattr(runner, "_threads", recording)
    monkeypatch.setattr(runner, "run_chunk", chunk_recording)
    assert_identical(sj.tune_cases(CASES, OPTIONS), serial)
    assert seen == [1, 2]  # (checked before any work, then for the planned chunks)
    assert len(ran) == 2 and all(name.startswith("sostiae-jax") for name in ran)  # the pool's


def test_two_workers_give_the_results_of_one_process(serial):
    seen = []
    two = sj.tune_cases(
        CASES,
        OPTIONS,
        workers=2,
        worker_env=[{"SOSTIAE_TEST_WORKER": "a"}, {"SOSTIAE_TEST_WORKER": "b"}],
        on_chunk=lambda indices, results: seen.append(sorted(indices)),
    )
    assert sorted(seen) == CHUNKS  # once per chunk; both workers had one
    assert_identical(two, serial)


def test_any_executor_streams_chunks_and_is_not_shut_down(serial, capsys):
    seen = []
    with ThreadPoolExecutor(2) as pool:
        batch = sj.tune_cases(
            CASES,
            OPTIONS,
            executor=pool,
            progress=True,
            on_chunk=lambda indices, results: seen.append((list(indices), len(results))),
        )
        assert pool.submit(lambda: "still running").result() == "still running"
    assert sorted(seen) == [(chunk, 2) for chunk in CHUNKS]
    assert "4/4" in capsys.readouterr().err  # the bar moved per chunk, to the end
    assert_identical(batch, serial)


class _NotAnExecutor:
    def get_executor(self, pure=True):  # what a distributed.Client has
        raise AssertionError("never called")


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        ({"workers": 0}, "workers="),
        ({"workers": 2, "worker_env": [{}]}, "worker_env:"),
        ({"executor": object()}, "executor: object is not a concurrent.futures.Executor"),
        ({"executor": _NotAnExecutor()}, r"pass client.get_executor\(pure=False\)"),
        ({"executor": ThreadPoolExecutor(1), "workers": 2}, "workers, executor"),
        ({"threads": 0}, "threads=0: must be a positive integer"),
        ({"threads": True}, "threads=True: must be a positive integer"),
        ({"threads": 2, "workers": 2}, "threads, workers/executor: threads run chunks in this"),
        ({"threads": 2, "executor": ThreadPoolExecutor(1)}, "threads, workers/executor"),
        (
            {"executor": ThreadPoolExecutor(1), "worker_env": [{"A": "1"}]},
            "worker_env, executor: the environment belongs to whoever starts",
        ),
    ],
)
def test_bad_worker_arguments(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment) as error:
        sj.tune_cases(CASES, OPTIONS, **kwargs)
    assert "\n" not in str(error.value)
    if "worker_env" not in kwargs:  # tune_batch takes workers= and executor= only
        with pytest.raises(ValueError, match=fragment):
            sj.tune_batch(["1/(s+1)^3"], ts=2.5, po=1.0, **kwargs)


def test_an_executor_that_was_shut_down():
    pool = ThreadPoolExecutor(1)
    pool.shutdown()
    with pytest.raises(ValueError, match="executor: it has been shut down"):
        sj.tune_cases(CASES, OPTIONS, executor=pool)


# --- a worker of the local pool that dies ---------------------------------------------------


class _FlakyPool(Executor):
    """A stand-in for the package's pool: runs chunks in this process, but from its
    ``breaks_at``-th chunk on it is broken (as a ProcessPoolExecutor whose worker died: every
    pending future fails with BrokenProcessPool)."""

    made: list["_FlakyPool"] = []

    def __init__(self, breaks_at: float):
        self.breaks_at = breaks_at
        self.submitted = 0
        self.futures: list[Future] = []
        self.shut = False

    def submit(self, fn, *args):
        self.submitted += 1
        future: Future = Future()
        if self.submitted >= self.breaks_at:
            for pending in [future, *self.futures]:
                if not pending.done():
                    pending.set_exception(BrokenProcessPool("a worker died"))
        else:
            future.set_result(fn(*args))
        self.futures.append(future)
        return future

    def shutdown(self, wait=True, *, cancel_futures=False):
        self.shut = True


def _flaky(breaks):
    """``_local_pool`` whose first pool breaks at its 2nd chunk, the next ``breaks - 1`` at
    their first, and the later ones never."""

    def make(workers, worker_env):
        count = len(_FlakyPool.made)
        pool = _FlakyPool(2 if count == 0 else 1 if count < breaks else float("inf"))
        _FlakyPool.made.append(pool)
        return pool

    return make


def test_a_broken_pool_is_restarted_for_the_unfinished_chunks(serial, monkeypatch, caplog):
    _FlakyPool.made = []
    monkeypatch.setattr(runner, "_local_pool", _flaky(breaks=1))
    seen = []
    batch = sj.tune_cases(
        CASES, OPTIONS, workers=2, on_chunk=lambda indices, _: seen.append(list(indices))
    )
    assert seen == CHUNKS  # the first chunk had finished: handed over once, not rerun
    assert [pool.submitted for pool in _FlakyPool.made] == [2, 1]
    assert all(pool.shut for pool in _FlakyPool.made)
    assert "a worker process died; starting the pool again for 1 unfinished chunks" in caplog.text
    assert_identical(batch, serial)


def test_a_pool_that_keeps_breaking_gives_up(monkeypatch):
    _FlakyPool.made = []
    monkeypatch.setattr(runner, "_local_pool", _flaky(breaks=99))
    seen = []
    with pytest.raises(BrokenProcessPool, match="died 4 times in this run; 2 cases in 1 chunks"):
        sj.tune_cases(
            CASES, OPTIONS, workers=2, on_chunk=lambda indices, _: seen.append(list(indices))
        )
    assert seen == [[0, 1]] and len(_FlakyPool.made) == runner.RESTARTS + 1


def _hold(marker, fn, *args):
    """Run in a worker: say which process runs the chunk, then wait to be killed."""
    with open(marker, "a") as stream:
        stream.write(f"{os.getpid()}\n")
    time.sleep(120)
    return fn(*args)


class _HeldPool(Executor):
    """The package's real pool, whose first chunk waits (in :func:`_hold`) to be killed."""

    def __init__(self, pool, marker):
        self.pool, self.marker, self.held = pool, marker, False

    @property
    def _processes(self):
        return self.pool._processes

    def submit(self, fn, *args):
        if self.held:
            return self.pool.submit(fn, *args)
        self.held = True
        return self.pool.submit(_hold, self.marker, fn, *args)

    def shutdown(self, wait=True, *, cancel_futures=False):
        self.pool.shutdown(wait=wait, cancel_futures=cancel_futures)


def _kill_first_pid(marker, killed, timeout=120.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if os.path.exists(marker) and open(marker).read().strip():
            pid = int(open(marker).read().split()[0])
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.02)


def test_a_killed_worker_of_the_local_pool_is_replaced(serial, monkeypatch, tmp_path, caplog):
    marker = str(tmp_path / "held")
    pools = []
    real = runner._local_pool

    def local_pool(workers, worker_env):
        pool = real(workers, worker_env)
        pools.append(pool)
        return _HeldPool(pool, marker) if len(pools) == 1 else pool

    monkeypatch.setattr(runner, "_local_pool", local_pool)
    killed: list[int] = []
    killer = threading.Thread(target=_kill_first_pid, args=(marker, killed), daemon=True)
    killer.start()
    seen = []
    batch = sj.tune_cases(
        CASES, OPTIONS, workers=2, on_chunk=lambda indices, _: seen.append(sorted(indices))
    )
    killer.join(1.0)
    assert killed and killed[0] != os.getpid()
    assert len(pools) == 2  # one restart
    assert sorted(seen) == CHUNKS  # every chunk once: none lost, none twice
    assert "a worker process died" in caplog.text
    assert_identical(batch, serial)


def test_compiling_ahead_changes_no_result(serial, monkeypatch):
    monkeypatch.setattr(runner, "COMPILE_AHEAD", False)
    assert_identical(sj.tune_cases(CASES, OPTIONS, threads=1), serial)


def _recording_warm_ups(monkeypatch, seen: list) -> None:
    """Replace the runner's warm-up steps by two per chunk that record (thread, step, chunk)."""

    def steps(name):
        def record(chunk):
            seen.append((threading.current_thread().name, name, chunk.size))

        return lambda chunk, *options: [partial(record, chunk)]

    monkeypatch.setattr(runner, "later_warm_ups", steps("search"))
    monkeypatch.setattr(runner, "report_warm_ups", steps("report"))


def test_a_chunk_warms_its_later_programs_on_a_thread_of_its_own(monkeypatch):
    # the reporting grid's programs, then the report's, on a thread joined with the chunk
    seen: list = []
    _recording_warm_ups(monkeypatch, seen)
    sj.tune_cases(CASES, OPTIONS, threads=1)
    assert seen == [("sostiae-jax-ahead", step, 2) for _ in CHUNKS for step in ("search", "report")]
    assert not [t for t in threading.enumerate() if t.name == "sostiae-jax-ahead"]
    seen.clear()
    monkeypatch.setattr(runner, "COMPILE_AHEAD", False)
    sj.tune_cases(CASES, OPTIONS, threads=1)
    assert seen == []


def test_a_chunks_reporting_batch_is_built_ahead_while_the_search_runs(monkeypatch):
    # the compile-ahead thread builds it (it needs it first), else the search when it ranks
    from sostiae_jax import batching

    built = []
    ready = threading.Event()
    original, search = batching._grid_batch, runner.search_chunk

    def recording(members, scales, role, key):
        built.append((role, threading.current_thread().name))
        batch = original(members, scales, role, key)
        if role == "report":
            ready.set()
        return batch

    def waiting(chunk, options):  # (so that the test does not race the ahead thread)
        ready.wait(20.0)
        ready.clear()
        return search(chunk, options)

    monkeypatch.setattr(batching, "_grid_batch", recording)
    monkeypatch.setattr(runner, "search_chunk", waiting)
    sj.tune_cases(CASES, OPTIONS, threads=1)
    caller = threading.current_thread().name
    assert built == [("search", caller), ("report", "sostiae-jax-ahead")] * len(CHUNKS)
    built.clear()
    monkeypatch.setattr(runner, "search_chunk", search)
    monkeypatch.setattr(runner, "COMPILE_AHEAD", False)
    sj.tune_cases(CASES, OPTIONS, threads=1)
    assert built == [("search", caller), ("report", caller)] * len(CHUNKS)


def test_compiling_ahead_leaves_errors_to_the_stages(serial, monkeypatch):
    def failing(chunk, options):
        return [lambda: 1 / 0]

    seen: list = []
    _recording_warm_ups(monkeypatch, seen)
    monkeypatch.setattr(runner, "later_warm_ups", failing)
    assert_identical(sj.tune_cases(CASES, OPTIONS, threads=1), serial)
    assert seen == []  # nothing more is warmed after an error


def test_compiling_ahead_stops_with_its_chunk_at_ctrl_c_and_on_another_configuration(monkeypatch):
    import jax

    from sostiae_jax import interrupt
    from sostiae_jax._setup import tracing_context

    ran = []
    steps = [lambda: ran.append(1)] * 2
    monkeypatch.setattr(runner, "later_warm_ups", lambda chunk, options: steps)
    monkeypatch.setattr(runner, "report_warm_ups", lambda chunk: [])
    chunk = types.SimpleNamespace(groups=[])  # (no reporting-grid arrays to build)
    stopped = threading.Event()
    runner._warm_ahead(chunk, OPTIONS, tracing_context(), stopped)
    assert ran == [1, 1]
    stopped.set()  # the chunk's block has ended: nothing more is warmed
    runner._warm_ahead(chunk, OPTIONS, tracing_context(), stopped)
    assert ran == [1, 1]
    interrupt.request()  # Ctrl-C: nothing more is warmed
    try:
        runner._warm_ahead(chunk, OPTIONS, tracing_context(), threading.Event())
    finally:
        interrupt._EVENT.clear()
    assert ran == [1, 1]
    # a caller under another JAX configuration (thread-local) would call other programs
    with jax.numpy_rank_promotion("raise"):
        context = tracing_context()
    runner._warm_ahead(chunk, OPTIONS, context, threading.Event())
    assert ran == [1, 1]
