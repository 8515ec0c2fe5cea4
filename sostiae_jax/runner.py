"""Running many problems: chunk scheduling, execution in this process or on an executor,
streaming results, progress.

:func:`tune_problems` prepares every problem, cuts chunks (:func:`sostiae_jax.batching.plan_chunks`)
and runs them: in this process, :data:`THREADS` at a time on threads of its own (the default),
or submitted to a ``concurrent.futures.Executor``: ``workers=N`` creates a local pool of spawned
processes; ``executor=`` takes any executor the caller owns, such as a Dask
``distributed.Client(...).get_executor(pure=False)`` (see :mod:`sostiae_jax.cluster`), an
``mpi4py`` ``MPIPoolExecutor`` or a ``ProcessPoolExecutor``. All three go through the same loop
(:func:`_stream`). Results stream back as chunks finish: each finished chunk is handed to
``on_chunk(indices, results)`` exactly once (so a caller can write its rows atomically as they
come) and the progress bar moves; the return value is in input order. The package never shuts
down an executor it was given.

Faults. A worker of the package's own pool that dies (killed, out of memory) breaks a
``ProcessPoolExecutor`` (``BrokenProcessPool``; it has no retries): the runner then starts a new
pool and resubmits the chunks that had not finished, at most :data:`RESTARTS` times (each
restart is logged as a warning by the ``sostiae_jax.runner`` logger). Dask reruns the chunk of
a dead worker itself. An executor the caller owns is never restarted: its errors propagate.

Threads. A chunk is a loop of short jitted calls with NumPy work between them, and a small
chunk's calls (a few dozen lanes, thousands of time steps) keep less than one core busy; so this
process runs :data:`THREADS` chunks at once, at most the machine's cores, and one more where
every chunk is small (:data:`SMALL_CHUNK`; JAX releases the GIL while a program runs, and the
compiled programs are shared). The chunks are cut as for one thread and each is the same
computation, so the results do not depend on ``threads`` (bit-identical; ``tests/test_runner.py``).

Compiling ahead. A chunk's first run in a process traces, lowers and compiles its programs
stage by stage; those of its stages on the reporting grid (the ranking, the polish, the
report's responses) depend only on the chunk's shapes, so :func:`run_chunk` makes them ready on
a thread of its own while the search grid's stages run (:data:`COMPILE_AHEAD`), and a stage
that reaches its program while it compiles waits for it. Once they are ready, the thread only
looks them up.

Ctrl-C (:mod:`sostiae_jax.interrupt`) stops the run after the current jitted call: the pending
chunks are cancelled, running threads stop at their next jitted call, the package's own worker
processes are stopped, and :class:`~sostiae_jax.interrupt.Interrupted` (a ``KeyboardInterrupt``)
propagates; every chunk finished before it has been handed over.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import (
    FIRST_COMPLETED,
    Executor,
    Future,
    ProcessPoolExecutor,
    ThreadPoolExecutor,
    wait,
)
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from functools import partial
from typing import Any

from ._setup import relieve_map_pressure, tracing_context
from .batching import Chunk, Prepared, Problem, make_chunk, plan_chunks, prepare
from .case import Case, TuneOptions
from .interrupt import check, deferred_sigint, requested
from .report import report_chunk, report_warm_ups
from .search import later_warm_ups, search_chunk

__all__ = ["tune_problems", "run_chunk", "OnChunk", "RESTARTS", "THREADS", "COMPILE_AHEAD"]

_log = logging.getLogger(__name__)

OnChunk = Callable[[list[int], list[Any]], None]


def run_chunk(items: Sequence[Prepared], options: TuneOptions) -> list[Any]:
    """Search and report one chunk of prepared problems (in this process)."""
    relieve_map_pressure()
    chunk = make_chunk(list(items), options.chunk_size)
    with _compiled_ahead(chunk, options):
        outcome = search_chunk(chunk, options)
        return report_chunk(chunk, outcome, options)


#: Whether :func:`run_chunk` makes the programs of a chunk's later stages ready on a thread
#: of its own while the search grid's stages run (:func:`_compiled_ahead`). Set (a) of
#: ``benchmarks/throughput.py`` (264 cases, one chunk), side by side with the commit before in
#: fresh processes (``benchmarks/versions.py --once``, 2026-12-16, 2-core Xeon VM): first call
#: 8.0 / 8.1 / 7.6 / 8.5 / 7.2 / 9.0 / 7.8 / 7.5 -> 6.4 / 6.8 / 7.4 / 6.3 / 5.9 / 8.7 / 6.9 /
#: 6.5 s without a persistent cache (the process keeping 1.47 -> 1.77-1.79 cores busy), 8.2 /
#: 7.8 / 10.0 / 9.8 / 8.6 / 8.2 -> 7.6 / 6.7 / 10.2 / 6.5 / 6.9 / 6.6 s with a fresh program
#: store (``--cache``); whole cold ``tune-batch`` processes (``versions.py --process``) 11.0 /
#: 10.0 / 8.6 / 8.1 -> 9.7 / 8.5 / 8.0 / 8.1 s; set (b) (three chunks, already compiled two at
#: a time) 18.5 / 17.4 -> 16.3 / 15.8 s with a fresh store, within noise without; second calls
#: and warm-cache processes unchanged; results identical.
COMPILE_AHEAD = True


def _warm_ahead(chunk: Chunk, options: TuneOptions, context: Any, stopped: threading.Event) -> None:
    """Build ``chunk``'s reporting-grid arrays (:attr:`sostiae_jax.batching.Group.report`),
    then make ready the programs of its ranking and polish on the reporting grid, then of its
    report, one at a time in the order the chunk needs them
    (:meth:`sostiae_jax._setup._Program.warm`). Stops when the chunk's block ends
    (``stopped``) or at a Ctrl-C, and leaves any error to the stage's own call (which
    compiles and raises it). Does nothing when this thread's JAX configuration is not the
    caller's (``context``, set in the caller's thread): its programs would be others."""
    if tracing_context() != context:
        return
    try:
        for group in chunk.groups:  # built here, while the search grid's stages run
            group.report  # noqa: B018 (built on first use)
        for step in later_warm_ups(chunk, options) + report_warm_ups(chunk):
            if stopped.is_set() or requested():
                return
            step()
    except Exception as error:  # noqa: BLE001 (the call itself compiles and raises)
        _log.debug("compiling ahead failed: %s", error)


@contextmanager
def _compiled_ahead(chunk: Chunk, options: TuneOptions) -> Iterator[None]:
    """Within the block (a chunk's search and report), :func:`_warm_ahead` runs on a thread
    of the package's own, stopped and joined when the block ends (after the program it is
    making ready, if any): a cold process traces, lowers and compiles the reporting grid's
    programs while the search grid's run, and a stage that meets its program still compiling
    waits for it (:meth:`sostiae_jax._setup._Program.warm`). Once the programs are ready (a
    second call), the thread only looks them up."""
    if not COMPILE_AHEAD:
        yield
        return
    stopped = threading.Event()
    thread = threading.Thread(
        target=_warm_ahead,
        args=(chunk, options, tracing_context(), stopped),
        name="sostiae-jax-ahead",
        daemon=True,
    )
    thread.start()
    try:
        yield
    finally:
        stopped.set()
        thread.join()


#: Chunks run at once in this process by default (at most the machine's cores): set (b) of
#: ``benchmarks/throughput.py`` (38 cases in 3 chunks), one thread against two in fresh
#: processes (``benchmarks/versions.py --set b``, 2026-12-15, 2 cores): first call (compiles
#: included) 21.7 / 17.6 -> 14.0 / 14.5 s, second call 1.26 / 1.03 -> 0.68 / 0.70 s; 4096 cases
#: of set (a) 47.5 -> 36.2 s; the results bit-identical (``benchmarks/README.md``).
THREADS = 2
#: A run whose chunks all have at most this many problems, and more chunks than
#: :data:`THREADS`, runs one chunk more at once: such a chunk's calls keep less than one core
#: busy. Set (b) (chunks of 18, 12 and 8 problems) on 3 threads against 2 (2 cores,
#: 2026-12-16): its second call 0.63 / 0.65, 0.64 / 0.67 -> 0.57 / 0.60, 0.54 / 0.59 s (min /
#: median of 10, ``benchmarks/search_knobs.py``), its first call within noise (11.6 / 12.8 /
#: 11.6 -> 11.6 / 13.2 / 11.3 s, ``versions.py --set b --once``), bit-identical. Chunks of 512
#: gain nothing from it (4096 cases of set (a): 28.8 / 28.6 -> 29.2 / 26.5 s) and hold more
#: memory (16384 cases: 3.1 -> 3.7 GB peak), so big chunks keep :data:`THREADS`.
SMALL_CHUNK = 64


def _run_problems(problems: Sequence[Problem], options: TuneOptions) -> list[Any]:
    """What a worker runs: prepare and tune one chunk of problems."""
    return run_chunk([prepare(problem, options) for problem in problems], options)


def _worker_init(environments: Any) -> None:
    """Give a worker process of ``workers=N`` its own environment before JAX's backend starts
    there, and leave Ctrl-C to the parent (it stops the run; the workers are then stopped).

    If the parent's ``__main__`` imported the package (so jax is already imported in this
    spawned process), ``JAX_PLATFORMS`` is read too late by jax itself: it is then applied to
    jax's config, which works as long as no backend has started.
    """
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = environments.get()
    os.environ.update(env)
    if "jax" in sys.modules and "JAX_PLATFORMS" in env:
        import jax

        jax.config.update("jax_platforms", env["JAX_PLATFORMS"])
    from ._setup import configure_jax

    configure_jax()


def _local_pool(workers: int, worker_env: Sequence[dict[str, str]] | None) -> Executor:
    context = multiprocessing.get_context("spawn")
    environments = context.Queue()
    for env in worker_env or [{}] * workers:
        environments.put(dict(env))
    return ProcessPoolExecutor(
        workers, mp_context=context, initializer=_worker_init, initargs=(environments,)
    )


def _parallelism(executor: Executor) -> int:
    for attribute in ("_max_workers", "max_workers"):
        value = getattr(executor, attribute, None)
        if isinstance(value, int) and value > 0:
            return value
    client = getattr(executor, "_client", None)
    if client is not None:
        try:
            return max(1, sum(client.nthreads().values()))
        except Exception:  # noqa: BLE001 - a cluster that cannot say how big it is
            return 2
    return 2


def tune_problems(
    problems: Sequence[Problem],
    options: TuneOptions,
    *,
    progress: bool = False,
    on_chunk: OnChunk | None = None,
    workers: int = 1,
    worker_env: Sequence[dict[str, str]] | None = None,
    executor: Executor | None = None,
    threads: int | None = None,
) -> list[Any]:
    """Tune ``problems`` in chunks; results in input order (see the module docstring).

    ``threads``: chunks run at once in this process (default :data:`THREADS`, at most the
    machine's cores, one more for many small chunks, see :data:`SMALL_CHUNK`; ``1`` runs them
    one after another); the results are the same for any.

    ``workers > 1`` runs chunks in that many spawned processes (each compiles its own programs,
    so this pays off on long runs and on machines with more cores than one XLA computation
    uses); ``worker_env``, one mapping per worker, is put into each worker's environment before
    JAX starts there (e.g. ``CUDA_VISIBLE_DEVICES``). ``executor`` submits chunks to an executor
    the caller owns; its workers' environment is set by whoever starts them, so ``worker_env``
    cannot go with it.
    """
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers={workers!r}: must be a positive integer")
    if executor is not None:
        if not isinstance(executor, Executor):
            hint = (
                "for a distributed.Client pass client.get_executor(pure=False)"
                if hasattr(executor, "get_executor")
                else "pass e.g. distributed.Client(...).get_executor(pure=False) or a "
                "ProcessPoolExecutor"
            )
            raise ValueError(
                f"executor: {type(executor).__name__} is not a concurrent.futures.Executor; {hint}"
            )
        if workers != 1:
            raise ValueError("workers, executor: give one of them (the executor has workers)")
        if worker_env is not None:
            raise ValueError(
                "worker_env, executor: the environment belongs to whoever starts the executor's "
                "workers (e.g. LocalCluster(env=...) or the nanny's environ config; see "
                "sostiae_jax.cluster); worker_env is for workers=N"
            )
    _threads(threads, workers, executor)  # checked before any work (the default needs chunks)
    if worker_env is not None and len(worker_env) != workers:
        raise ValueError(
            f"worker_env: give one mapping per worker ({workers}), got {len(worker_env)}"
        )
    prepared = [prepare(problem, options) for problem in problems]
    parallel = workers if executor is None else _parallelism(executor)
    chunks = plan_chunks(prepared, options.chunk_size, parallel)
    threads = _threads(threads, workers, executor, chunks)
    results: list[Any] = [None] * len(prepared)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(prepared), unit="case", desc="tuning")

    def finished(indices: list[int], chunk_results: list[Any]) -> None:
        for index, result in zip(indices, chunk_results, strict=True):
            results[index] = result
        if on_chunk is not None:
            on_chunk(indices, chunk_results)
        if bar is not None:
            bar.update(len(indices))

    try:
        with deferred_sigint():
            if executor is not None:
                _stream(executor, chunks, _remote(problems, options), finished)
            elif workers == 1 and (threads == 1 or len(chunks) == 1):
                for indices in chunks:
                    check()
                    finished(indices, run_chunk([prepared[i] for i in indices], options))
            elif workers == 1:
                with ThreadPoolExecutor(threads, thread_name_prefix="sostiae-jax") as pool:
                    _stream(pool, chunks, _local(prepared, options), finished, drain=True)
            else:
                _run_local(workers, worker_env, chunks, problems, options, finished)
    finally:
        if bar is not None:
            bar.close()
    return results


def _threads(
    threads: int | None,
    workers: int,
    executor: Executor | None,
    chunks: Sequence[Sequence[int]] | None = None,
) -> int:
    """The number of threads to run ``chunks`` on in this process (checked): by default
    :data:`THREADS`, at most the machine's cores, and one more where there are more chunks
    than that and none has more than :data:`SMALL_CHUNK` problems."""
    elsewhere = workers != 1 or executor is not None
    if threads is None:
        if elsewhere:
            return 1
        base = max(1, min(THREADS, os.cpu_count() or 1))
        if chunks and len(chunks) > base and max(map(len, chunks)) <= SMALL_CHUNK:
            return base + 1
        return base
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads={threads!r}: must be a positive integer")
    if threads > 1 and elsewhere:
        raise ValueError(
            "threads, workers/executor: threads run chunks in this process; with workers or an "
            "executor leave threads out (or give 1)"
        )
    return threads


#: A chunk's indices -> the call that tunes it (what is submitted).
Task = Callable[[list[int]], Callable[[], list[Any]]]


def _remote(problems: Sequence[Problem], options: TuneOptions) -> Task:
    """A chunk's task for another process: its problems, prepared there."""
    return lambda indices: partial(_run_problems, [problems[i] for i in indices], options)


def _local(prepared: Sequence[Prepared], options: TuneOptions) -> Task:
    """A chunk's task for a thread of this process: its problems as prepared here."""
    return lambda indices: partial(run_chunk, [prepared[i] for i in indices], options)


#: How many times the package's own pool (``workers=N``) is started again after a worker
#: process died, in one run.
RESTARTS = 3


def _run_local(workers, worker_env, chunks, problems, options, finished) -> None:
    """Run ``chunks`` on the package's own pool; when a worker dies, start a new pool for the
    chunks that did not finish (at most :data:`RESTARTS` times)."""
    todo = list(chunks)
    for attempt in range(RESTARTS + 1):
        pool = _local_pool(workers, worker_env)
        try:
            todo = _stream(pool, todo, _remote(problems, options), finished, recover=True)
        except BaseException:
            _stop(pool)
            raise
        _stop(pool)  # every result is in: the idle workers need no slow, clean exit
        if not todo:
            return
        if attempt < RESTARTS:
            _log.warning(
                "workers=%d: a worker process died; starting the pool "
                "again for %d unfinished chunks (restart %d of at most %d)",
                workers,
                len(todo),
                attempt + 1,
                RESTARTS,
            )
    raise BrokenProcessPool(
        f"workers={workers}: worker processes died {RESTARTS + 1} times in this run; "
        f"{sum(len(c) for c in todo)} cases in {len(todo)} chunks were not tuned (every chunk "
        "finished before was handed over)"
    )


def _stop(pool: Executor) -> None:
    """Stop the package's own pool at once: cancel what waits, end the running workers."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()


def _stream(
    pool: Executor, chunks, task: Task, finished, *, recover: bool = False, drain: bool = False
):
    """Submit every chunk (``pool.submit(task(indices))``), hand results over as they finish,
    cancel the rest on an error or a stop (what finished before it is handed over first).

    With ``recover`` (the package's own pool), a broken pool is not an error: the chunks that
    finished are handed over and the ones that did not are returned, in order, to be run again.
    Otherwise (or when nothing broke) returns ``[]``. With ``drain`` (the package's threads,
    which cannot be abandoned), a chunk's error lets the chunks already running finish, and
    those that succeed are handed over before it is raised (a stop ends them instead).
    """
    pending: dict[Future, list[int]] = {}
    unsent: list[list[int]] = []
    try:
        for number, indices in enumerate(chunks):
            try:
                future = pool.submit(task(indices))
            except BrokenProcessPool:
                if not recover:
                    raise
                unsent = list(chunks[number:])
                break
            except RuntimeError as error:
                if not recover and not pending and "after shutdown" in str(error):
                    raise ValueError(
                        f"executor: it has been shut down ({error}); pass a running one"
                    ) from None
                raise
            pending[future] = indices
        if unsent:
            return _salvage(pending, finished) + unsent
        while pending:
            done, _ = wait(pending, timeout=0.1, return_when=FIRST_COMPLETED)
            if recover and any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                return _salvage(pending, finished)
            # the chunks that finished are handed over before any error or stop is raised
            for future in sorted(done, key=lambda f: f.exception() is not None):
                finished(pending.pop(future), future.result())
            check()
    except BaseException as error:
        for future in pending:
            future.cancel()
        if drain and not isinstance(error, KeyboardInterrupt):
            for future in wait(pending)[0]:
                if not future.cancelled() and future.exception() is None:
                    finished(pending[future], future.result())
        raise
    return []


def _salvage(pending: dict[Future, list[int]], finished) -> list[list[int]]:
    """After the pool broke: hand over the chunks whose results had come, return the others."""
    wait(pending, timeout=30.0)  # a broken pool fails every pending future at once
    lost = []
    for future, indices in list(pending.items()):
        del pending[future]
        if future.done() and not future.cancelled() and future.exception() is None:
            finished(indices, future.result())
        else:
            future.cancel()
            lost.append(indices)
    return lost


def problems_of(cases: Sequence[Case]) -> list[Problem]:
    """One single-member problem per case."""
    return [Problem((case,)) for case in cases]
