"""The process-level guard against XLA's memory maps (sostiae_jax._setup.relieve_map_pressure)."""

import sys

import numpy as np
import pytest

import sostiae_jax as sj
from sostiae_jax import _setup

linux = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="memory maps are counted from /proc (Linux)"
)


@linux
def test_below_the_threshold_nothing_is_cleared(monkeypatch):
    cleared = []
    monkeypatch.setattr("jax.clear_caches", lambda: cleared.append(True))
    monkeypatch.setattr(_setup, "_map_limit", [10**9])
    assert _setup.relieve_map_pressure() is False and not cleared


@linux
def test_near_the_map_limit_the_compiled_programs_are_dropped_before_a_chunk(monkeypatch):
    import jax

    calls = []
    real = jax.clear_caches

    def clear():
        calls.append(_setup._map_count())
        real()

    monkeypatch.setattr("jax.clear_caches", clear)
    monkeypatch.setattr(_setup, "_map_limit", [2 * _setup._map_count()])  # at 50 %: clear
    result = sj.tune("1/(s+1)^2", ts=4.0, po=5.0, structure="PI", starts=4)
    assert calls, "the runner did not call relieve_map_pressure before its chunk"
    reference = sj.evaluate("1/(s+1)^2", result.kp, result.ki, 0.0, ts=4.0, po=5.0)
    np.testing.assert_allclose(result.objective, reference.objective, rtol=1e-9)


def test_off_linux_the_guard_is_a_no_op(monkeypatch):
    monkeypatch.setattr(_setup, "_map_limit", [None])
    assert _setup.relieve_map_pressure() is False
