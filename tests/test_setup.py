"""The process-level set-up (sostiae_jax._setup): the package's jit with its compiler options,
and the guard against XLA's memory maps (relieve_map_pressure)."""

import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor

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


# The program store: compiled programs kept between processes (_setup.program_store).

_STORED_PROGRAM = """
import json, sys
import jax.numpy as jnp
import numpy as np
from sostiae_jax import _setup


def solve(a, b, shift):
    return jnp.linalg.solve(a + shift * jnp.eye(3), b)  # a LAPACK custom call


program = _setup.jit(solve, static_argnames=("shift",))
lowered = []
real = program.top


class Counting:
    def lower(self, *args, **kwargs):
        lowered.append(True)
        return real.lower(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(real, name)


program.top = Counting()
a = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]])
x = np.asarray(program(a, np.array([1.0, 2.0, 3.0]), shift=0.5))
print(json.dumps({"lowered": len(lowered), "x": x.tolist()}))
"""


def test_a_program_stored_by_one_process_runs_in_the_next_without_tracing(tmp_path):
    """The second process loads the compiled program: it lowers nothing and gets the same
    solution, NumPy's. The program calls LAPACK, whose kernels jaxlib binds only when it lowers
    a program that needs them: without _prepare_targets the second process crashes."""
    import json
    import subprocess

    env = {**os.environ, "SOSTIAE_JAX_CACHE_DIR": str(tmp_path), "JAX_PLATFORMS": "cpu"}
    env.pop("SOSTIAE_JAX_PROGRAM_STORE", None)
    runs = []
    for _ in range(2):
        done = subprocess.run(
            [sys.executable, "-c", _STORED_PROGRAM], env=env, capture_output=True, text=True
        )
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    a = np.array([[4.5, 1.0, 0.0], [1.0, 3.5, 1.0], [0.0, 1.0, 2.5]])
    expected = np.linalg.solve(a, [1.0, 2.0, 3.0])
    assert runs[0]["lowered"] == 1 and runs[1]["lowered"] == 0
    np.testing.assert_allclose(runs[0]["x"], expected, rtol=1e-14)
    assert runs[1]["x"] == runs[0]["x"]
    assert len(list((tmp_path / "programs").glob("*.program"))) == 1


@pytest.fixture
def store(tmp_path, monkeypatch):
    """A fresh store for programs made in the test (JAX's own cache is left as it is)."""
    monkeypatch.setattr(_setup, "program_store", lambda: str(tmp_path))
    return tmp_path


def _stored(store):
    return sorted(path.name for path in store.glob("*.program"))


def test_each_distinct_call_signature_is_a_program_of_its_own(store):
    import jax.numpy as jnp

    @_setup.jit(static_argnames=("power",))
    def program(x, power):
        return jnp.sum(x**power)

    assert float(program(np.arange(3.0), power=2)) == 5.0
    assert float(program(np.arange(3.0) + 1.0, power=2)) == 14.0  # same program
    assert len(_stored(store)) == 1
    assert float(program(np.arange(4.0), power=2)) == 14.0  # another shape
    assert float(program(np.arange(3.0), power=3)) == 9.0  # another static value
    assert float(program(np.arange(3, dtype=np.int32), power=2)) == 5  # another dtype
    assert len(_stored(store)) == 4
    program._loaded.clear()  # as a new process: every call is loaded, none compiled
    program.top = None  # a lowering would fail
    assert float(program(np.arange(3.0) + 2.0, power=2)) == 29.0
    assert float(program(np.arange(3, dtype=np.int32), power=2)) == 5


def test_a_damaged_stored_program_is_compiled_again_and_replaced(store):
    @_setup.jit
    def program(x):
        return 3.0 * x

    assert float(program(2.0)) == 6.0
    (path,) = store.glob("*.program")
    path.write_bytes(b"not a program")
    program._loaded.clear()
    assert float(program(2.0)) == 6.0
    assert path.read_bytes() != b"not a program"
    program._loaded.clear()
    program.top = None
    assert float(program(5.0)) == 15.0  # the rewritten one loads


def test_a_stored_program_that_does_not_run_is_compiled_again_and_replaced(store, monkeypatch):
    """A process that loads a copy which fails as XLA's incomplete copies do (NOT_FOUND at run
    time): the first call compiles the program again, stores it anew and gets its value; the
    compiled program is kept for the next calls, and the rewritten file loads and runs."""
    import jax
    from jax.experimental import serialize_executable

    @_setup.jit
    def program(x):
        return x + 1.0

    assert float(program(1.0)) == 2.0 and len(_stored(store)) == 1
    (path,) = store.glob("*.program")
    os.utime(path, ns=(0, 0))  # so that the rewrite shows
    real_load, real_store = serialize_executable.deserialize_and_load, _setup._store
    loads, stores = [], []

    def broken(*_):
        loads.append(True)

        def run(*__):
            raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_iota not found")

        return run

    def counted(*args):
        stores.append(True)
        return real_store(*args)

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", broken)
    monkeypatch.setattr(_setup, "_store", counted)
    program._loaded.clear()  # as a new process
    assert float(program(4.0)) == 5.0 and loads == [True] and stores == [True]
    assert path.stat().st_mtime_ns > 0  # written anew
    assert float(program(5.0)) == 6.0 and loads == [True] and stores == [True]
    monkeypatch.setattr(serialize_executable, "deserialize_and_load", real_load)
    program._loaded.clear()
    program.top = None  # a lowering would fail: the rewritten file is loaded and runs
    assert float(program(6.0)) == 7.0 and len(_stored(store)) == 1


def test_a_loaded_program_is_checked_by_its_first_call_and_a_lasting_error_is_raised(
    store, monkeypatch
):
    """After a loaded program's first call has run, later calls go straight to it. A first
    call that fails, and fails again from a fresh compile, raises the error."""
    import jax

    @_setup.jit
    def program(x):
        return x * 2.0

    assert float(program(1.0)) == 2.0
    program._loaded.clear()
    assert float(program(2.0)) == 4.0  # loaded, then checked by this call
    (loaded,) = program._loaded.values()
    assert type(loaded) is _setup._Loaded and loaded.proven
    program._loaded.clear()
    attempts = []

    def failing(*_):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: out of memory")

    def load_or_compile(store, key, args, kwargs, load=True):
        attempts.append(load)
        return _setup._Loaded(failing) if load else failing

    monkeypatch.setattr(program, "_load_or_compile", load_or_compile)
    with pytest.raises(jax.errors.JaxRuntimeError, match="RESOURCE_EXHAUSTED"):
        program(3.0)
    assert attempts == [True, False]
    with pytest.raises(jax.errors.JaxRuntimeError, match="RESOURCE_EXHAUSTED"):
        program(3.0)  # the fresh program is kept: its own errors are the caller's
    assert attempts == [True, False]


def test_threads_meeting_a_loaded_program_that_does_not_run_compile_it_once(store, monkeypatch):
    """Two threads whose first calls of a loaded copy fail together: one compiles the program
    again, the other runs the call with that program; both get their values."""
    import jax
    from jax.experimental import serialize_executable

    @_setup.jit
    def program(x):
        return x - 1.0

    assert float(program(1.0)) == 0.0
    program._loaded.clear()
    together = threading.Barrier(2, timeout=30)

    def broken(*_):
        def run(*__):
            together.wait()  # both threads are inside the failing call
            raise jax.errors.JaxRuntimeError("NOT_FOUND: Function wrapped_iota not found")

        return run

    made = []
    real = program._load_or_compile

    def counted(*args, load=True):
        made.append(load)
        return real(*args, load=load)

    monkeypatch.setattr(serialize_executable, "deserialize_and_load", broken)
    monkeypatch.setattr(program, "_load_or_compile", counted)
    with ThreadPoolExecutor(2) as pool:
        values = list(pool.map(lambda x: float(program(x)), [5.0, 7.0]))
    assert values == [4.0, 6.0] and made == [True, False]  # loaded once, compiled once


def test_a_program_the_store_refuses_is_compiled_through_jaxs_cache(store, monkeypatch):
    """A program whose custom calls a new process might not have ready is not stored; it is
    compiled as jax.jit would (JAX's cache written as usual), not by the store's compile."""

    def refuse(targets):
        raise ValueError("custom calls outside LAPACK: ['other']")

    def unexpected(*_):
        raise AssertionError("compiled for the store")

    monkeypatch.setattr(_setup, "_prepare_targets", refuse)
    monkeypatch.setattr(_setup, "_compile", unexpected)

    @_setup.jit
    def program(x):
        return x / 2.0

    assert float(program(3.0)) == 1.5 and _stored(store) == []


_CACHE_WRITES = """
import json, os, sys
import jax
import jax.numpy as jnp
from sostiae_jax import _setup

jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # every entry written


def packaged(x):
    return jnp.sin(x) * 3.0


def users(x):
    return jnp.cos(x) * 5.0


_setup.jit(packaged)(jnp.arange(4.0)).block_until_ready()
jax.jit(users)(jnp.arange(4.0)).block_until_ready()
print(json.dumps(sorted(os.listdir(sys.argv[1]))))
"""


def test_the_packages_compiles_go_to_the_store_and_a_users_to_jaxs_cache(tmp_path):
    """With the store on, the package's programs are not written to JAX's persistent cache
    as well (the store keeps them); a user's own program still is."""
    import json
    import subprocess

    from jax._src import config

    if not isinstance(
        getattr(config, "persistent_cache_min_compile_time_secs", None), config.State
    ):
        pytest.skip("this JAX has no thread-local minimum compile time: its cache is written")

    env = {**os.environ, "SOSTIAE_JAX_CACHE_DIR": str(tmp_path), "JAX_PLATFORMS": "cpu"}
    env.pop("SOSTIAE_JAX_PROGRAM_STORE", None)
    done = subprocess.run(
        [sys.executable, "-c", _CACHE_WRITES, str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    names = json.loads(done.stdout.strip().splitlines()[-1])
    assert "programs" in names and len(list((tmp_path / "programs").glob("*.program"))) == 1
    entries = [name for name in names if name != "programs" and not name.endswith("-atime")]
    assert any("users" in name for name in entries), names
    assert not any("packaged" in name for name in entries), names


def test_a_program_jax_already_holds_is_compiled_again_for_the_store(store, monkeypatch):
    """Compiled before the store was on (JAX's in-memory cache may answer the next compile
    without XLA): the store still gets a program of its own, and it loads."""

    @_setup.jit
    def program(x):
        return x * 4.0

    monkeypatch.setattr(_setup, "program_store", lambda: None)
    assert float(program(2.0)) == 8.0
    monkeypatch.setattr(_setup, "program_store", lambda: str(store))
    assert float(program(3.0)) == 12.0 and len(_stored(store)) == 1
    program._loaded.clear()
    program.top = None
    assert float(program(5.0)) == 20.0


def test_a_compile_answered_by_jaxs_cache_is_done_again_for_the_store(store, monkeypatch):
    """An executable JAX loaded from its persistent cache does not serialise whole (jax
    0.10.2), so after a cache hit the program is compiled once more, under STORE_VARIANT."""
    import jax

    calls = []
    real = jax.stages.Lowered.compile

    def compile(self, compiler_options=None, **kwargs):
        calls.append(compiler_options)
        if compiler_options is None:
            _setup._on_event("/jax/compilation_cache/cache_hits")  # as JAX reports a hit
        return real(self, compiler_options, **kwargs)

    monkeypatch.setattr(jax.stages.Lowered, "compile", compile)

    @_setup.jit
    def program(x):
        return x * x

    assert float(program(3.0)) == 9.0
    assert calls == [None, _setup.STORE_VARIANT] and len(_stored(store)) == 1


def test_a_static_argument_without_a_stable_name_is_compiled_in_each_process(store):
    class Opaque:  # its repr carries its address: no name that another process could share
        def __hash__(self):
            return 0

        def __eq__(self, other):
            return isinstance(other, Opaque)

    @_setup.jit(static_argnames=("tag",))
    def program(x, tag):
        return x - 1.0

    assert float(program(1.0, tag=Opaque())) == 0.0
    assert _stored(store) == []


def test_the_store_follows_jaxs_cache_and_can_be_turned_off(monkeypatch, tmp_path):
    monkeypatch.setattr(_setup, "_jax_cache_dir", lambda: str(tmp_path))
    monkeypatch.delenv("SOSTIAE_JAX_PROGRAM_STORE", raising=False)
    assert _setup.program_store() == os.path.join(str(tmp_path), "programs")
    monkeypatch.setenv("SOSTIAE_JAX_PROGRAM_STORE", "0")
    assert _setup.program_store() is None
    monkeypatch.delenv("SOSTIAE_JAX_PROGRAM_STORE")
    monkeypatch.setattr(_setup, "_jax_cache_dir", lambda: None)
    assert _setup.program_store() is None


def test_clearing_the_programs_drops_those_loaded_from_the_store(store):
    @_setup.jit
    def program(x):
        return x / 2.0

    assert float(program(4.0)) == 2.0 and program._cache_size() == 1
    program._warmed.add("a key warmed without the store")
    _setup.clear_programs()
    assert program._cache_size() == 0 and not program._warmed
    assert float(program(4.0)) == 2.0


def test_a_program_follows_jaxs_tracing_configuration(store):
    """The key holds JAX's tracing configuration, as jax.jit's does: a program traced under
    one setting is not what a call under another gets (here rank promotion, which changes
    whether the program traces at all)."""
    import jax

    @_setup.jit
    def program(x, y):
        return x + y

    x, y = np.ones(3), np.ones((2, 3))
    np.testing.assert_array_equal(program(x, y), np.full((2, 3), 2.0))
    with jax.numpy_rank_promotion("raise"), pytest.raises(ValueError, match="rank"):
        program(x, y)
    assert len(_stored(store)) == 1


def _holding_compiles(monkeypatch, held: tuple):
    """From now, the shape of the first argument of each program compiled; a compile of shape
    ``held`` sets ``entered`` and waits for ``release``. Returns ``(shapes, entered, release)``."""
    import threading

    compiled: list[tuple] = []
    entered, release = threading.Event(), threading.Event()
    real = _setup._compile

    def counting(lowered, options):
        shape = lowered.args_info[0][0].shape
        compiled.append(shape)
        if shape == held:
            entered.set()
            assert release.wait(30)
        return real(lowered, options)

    monkeypatch.setattr(_setup, "_compile", counting)
    return compiled, entered, release


def test_threads_calling_a_new_program_at_once_compile_and_store_it_once(store, monkeypatch):
    """The runner tunes chunks on threads: two threads meeting a program first at the same
    time compile (and store) it once, the second waits for it; a call of another signature
    does not wait. (Without the store, jax.jit itself compiles once.)"""
    import threading

    import jax.numpy as jnp

    # the first compile holds until the other threads have called
    compiled, entered, release = _holding_compiles(monkeypatch, (3,))

    @_setup.jit
    def program(x):
        return jnp.cumsum(x) * 2.0

    results: dict[str, np.ndarray] = {}

    def call(name, x):
        results[name] = np.asarray(program(x))

    first = threading.Thread(target=call, args=("first", np.arange(3.0)))
    first.start()
    assert entered.wait(30)
    same = threading.Thread(target=call, args=("same", np.arange(3.0) + 1.0))
    same.start()
    other = threading.Thread(target=call, args=("other", np.arange(4.0)))
    other.start()
    other.join(30)  # another signature compiles while the first is still held
    assert not other.is_alive() and compiled == [(3,), (4,)]
    release.set()
    first.join(30)
    same.join(30)
    assert compiled == [(3,), (4,)]  # the waiting thread did not compile it again
    assert len(_stored(store)) == 2
    np.testing.assert_array_equal(results["first"], [0.0, 2.0, 6.0])
    np.testing.assert_array_equal(results["same"], [2.0, 6.0, 12.0])
    np.testing.assert_array_equal(results["other"], [0.0, 2.0, 6.0, 12.0])


def test_a_warmed_program_is_ready_for_its_call_and_a_second_warm_is_a_no_op(store, monkeypatch):
    """The runner warms a chunk's later programs on another thread (runner.COMPILE_AHEAD):
    warm compiles and stores the call's program, the call then compiles nothing, a warm of a
    ready program does nothing, and a call arriving while a warm compiles waits for it."""
    import threading

    import jax.numpy as jnp

    compiled, entered, release = _holding_compiles(monkeypatch, (3,))

    @_setup.jit
    def program(x):
        return jnp.cumsum(x) + 1.0

    warming = threading.Thread(target=program.warm, args=(np.zeros(3),))
    warming.start()
    assert entered.wait(30)
    result = {}
    caller = threading.Thread(target=lambda: result.update(y=np.asarray(program(np.ones(3)))))
    caller.start()  # it waits for the warm-up rather than compiling the program again
    release.set()
    warming.join(30)
    caller.join(30)
    assert compiled == [(3,)] and len(_stored(store)) == 1
    np.testing.assert_array_equal(result["y"], [2.0, 3.0, 4.0])
    program.top = None  # nothing more may be lowered
    program.warm(np.zeros(3))
    np.testing.assert_array_equal(program(np.arange(3.0)), [1.0, 2.0, 4.0])
    assert compiled == [(3,)]


def test_without_the_store_warm_compiles_through_jax_jit_once(monkeypatch):
    import jax
    import jax.numpy as jnp

    monkeypatch.setattr(_setup, "program_store", lambda: None)
    compiles = []

    def listen(name, *args, **kwargs):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:

        @_setup.jit
        def program(x):
            return jnp.cumprod(x) - 1.0

        program.warm(np.full(5, 2.0))
        assert len(compiles) == 1
        program.warm(np.full(5, 3.0))  # ready: nothing runs or compiles
        np.testing.assert_array_equal(program(np.full(5, 2.0)), [1.0, 3.0, 7.0, 15.0, 31.0])
        assert len(compiles) == 1
        program.warm("not an array")  # bad input: the call itself raises, not the warm-up
        assert len(program._warmed) == 1  # (clear_programs empties it, see above)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_a_program_made_ready_while_the_programs_are_cleared_is_not_kept(store, monkeypatch):
    """clear_programs (the runner's relief of XLA's memory maps) drops what was compiled
    before it; a warm-up compiling meanwhile uses its program but does not keep it."""
    import threading

    import jax.numpy as jnp

    compiled, entered, release = _holding_compiles(monkeypatch, (2,))

    @_setup.jit
    def program(x):
        return jnp.cumsum(x) - 1.0

    warming = threading.Thread(target=program.warm, args=(np.zeros(2),))
    warming.start()
    assert entered.wait(30)
    _setup.clear_programs()
    release.set()
    warming.join(30)
    assert compiled == [(2,)] and not program._loaded
    np.testing.assert_array_equal(program(np.ones(2)), [0.0, 1.0])  # loaded from the store
