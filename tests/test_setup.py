"""The process-level set-up (sostiae_jax._setup): the package's jit with its compiler options,
and the guard against XLA's memory maps (relieve_map_pressure)."""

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


def test_the_packages_programs_carry_its_compiler_options(monkeypatch):
    import jax

    seen = []
    real = jax.jit

    def spy(function, **kwargs):
        seen.append(kwargs.get("compiler_options"))
        return real(function, **kwargs)

    monkeypatch.setattr("jax.jit", spy)
    program = _setup.jit(lambda x: 2.0 * x)
    assert seen == [_setup.COMPILER_OPTIONS, None]  # top-level, then the nested twin
    assert program._cache_size() == 0 and float(program(1.5)) == 3.0
    assert program._cache_size() == 1  # the call from Python ran the optioned program


def test_the_compiler_options_leave_a_users_xla_flags_alone():
    assert _setup.compiler_options("") == {"xla_cpu_use_fusion_emitters": False}
    assert _setup.compiler_options("--xla_cpu_multi_thread_eigen=false") == {
        "xla_cpu_use_fusion_emitters": False
    }
    assert _setup.compiler_options("--xla_cpu_use_fusion_emitters=true") == {}


def test_a_program_called_under_a_trace_runs_as_part_of_its_caller():
    """JAX refuses compiler options on a nested jit: inside the user's jit, grad or vmap the
    package's programs must still work, and give what the top-level program gives."""
    import jax
    import jax.numpy as jnp

    @_setup.jit(static_argnames=("power",))
    def program(x, power):
        return jnp.sum(x**power)

    x = jnp.array([1.0, 2.0, 3.0])
    assert float(program(x, power=3)) == 36.0
    assert float(jax.jit(lambda v: program(v, power=3))(x)) == 36.0
    np.testing.assert_allclose(jax.grad(lambda v: program(v, power=3))(x), 3.0 * x**2)
    np.testing.assert_allclose(jax.vmap(lambda v: program(v, power=2))(x[:, None]), x**2)
    # on constants inside the user's jit: no tracer among the arguments, still under a trace
    assert float(jax.jit(lambda: program(x, power=3))()) == 36.0  # x: a concrete array
    assert program._cache_size() == 1  # the traced calls went to the plain twin
