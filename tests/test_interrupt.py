"""Ctrl-C during a run: the flag that cannot be lost, and a run that stops between chunks."""

import gc
import signal

import pytest

import sostiae_jax as sj
from sostiae_jax import interrupt


def test_sigint_inside_a_gc_callback_is_not_lost():
    """The cause of the old flaky interrupt: a KeyboardInterrupt raised in a gc callback (JAX's
    ``_xla_gc_callback`` runs on every collection) is dropped; the deferred flag is not."""
    fired = []

    def callback(phase, info):
        if phase == "stop" and not fired:
            fired.append(True)
            signal.raise_signal(signal.SIGINT)

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with interrupt.deferred_sigint():
            gc.callbacks.append(callback)
            try:
                gc.collect()
            finally:
                gc.callbacks.remove(callback)
            assert fired and interrupt.requested()
            with pytest.raises(interrupt.Interrupted):
                interrupt.check()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_ignored_sigint_stays_ignored():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupt.deferred_sigint():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_run_stops_after_the_chunk_that_asked():
    cases = [sj.make_case(([1], [1, 2, 1]), ts, 5.0, "PI") for ts in (2.0, 2.5, 3.0, 3.5)]
    seen = []

    def on_chunk(indices, results):
        seen.append(indices)
        interrupt.request()  # as Ctrl-C does

    with pytest.raises(KeyboardInterrupt) as info:
        sj.tune_cases(cases, sj.TuneOptions(starts=4, chunk_size=1), on_chunk=on_chunk, threads=1)
    assert isinstance(info.value, interrupt.Interrupted)
    assert len(seen) == 1  # the finished chunk was handed over, nothing after it ran
    assert not interrupt.requested()  # the stop ended with the run it stopped
    # the next run starts with the flag cleared
    assert len(sj.tune_cases(cases[:1], sj.TuneOptions(starts=4, chunk_size=1))) == 1


def test_on_threads_a_stop_ends_the_running_chunks_and_keeps_the_finished_ones():
    """Two chunks run at once: a stop asked when the first is handed over ends the other at
    its next jitted call (or it is handed over too, if it finished by then); the waiting
    chunks are cancelled (one that a freed thread had just begun stops at its first jitted
    call), nothing is handed over after the stop, and no thread of the run is left."""
    import threading

    cases = [sj.make_case(([1], [1, 2, 1]), ts, 5.0, "PI") for ts in (2.0, 2.5, 3.0, 3.5)]
    seen = []

    def on_chunk(indices, results):
        assert len(results) == len(indices) and all(r.stable for r in results)
        seen.append(indices)
        interrupt.request()

    with pytest.raises(interrupt.Interrupted):
        sj.tune_cases(cases, sj.TuneOptions(starts=4, chunk_size=1), on_chunk=on_chunk, threads=2)
    assert 1 <= len(seen) <= 2  # at most the two that were running
    assert not [t for t in threading.enumerate() if t.name.startswith("sostiae-jax")]
    # the stop ends with its run: a later call that checks outside a run is not stopped
    assert not interrupt.requested()
    interrupt.check()
