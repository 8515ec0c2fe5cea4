"""JAX set-up done once at import: 64-bit floats and a persistent compilation cache.

Compiles of the tuner take seconds on a CPU, so unless the user has configured JAX's persistent
compilation cache, it is kept in ``$SOSTIAE_JAX_CACHE_DIR`` (default
``~/.cache/sostiae-jax/xla``); a second command-line run then skips most compiles.
Set ``SOSTIAE_JAX_CACHE_DIR=""`` to turn it off.

The package's own programs are compiled with :data:`COMPILER_OPTIONS` (through :func:`jit`, for
those programs only: a user's other JAX programs are untouched), and kept compiled between
processes in the :func:`program_store` beside JAX's cache, so that the next process loads them
without tracing and lowering them again.

Several CPU devices are *not* forced by default: one XLA CPU computation already uses more than
one core, and on a 2-core machine two forced host devices running at once were seen to deadlock
with jax 0.10 (see ``benchmarks/README.md``). ``SOSTIAE_JAX_CPU_DEVICES=N`` asks for N host
devices (it sets ``--xla_force_host_platform_device_count`` if ``XLA_FLAGS`` does not already).
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import logging
import math
import os
import pickle
import platform
import re
import threading
import weakref
from collections.abc import Callable
from functools import partial, update_wrapper
from typing import Any


def compiler_options(xla_flags: str) -> dict[str, Any]:
    """The XLA options of every program the package compiles, given the user's ``XLA_FLAGS``.

    ``xla_cpu_use_fusion_emitters=False``: the CPU backend's MLIR fusion emitters took 40 % of
    the compile time of the tuner's programs for no faster kernels. Measured by
    ``benchmarks/compile_options.py`` on the 264-case grid in fresh processes (2026-12-15,
    2-core Xeon VM, jax 0.10.2): XLA compile 11.8-13.6 s -> 7.1-7.7 s, first call 18.6-21.3 s
    -> 13.6-14.7 s, second call 4.5-4.7 s vs 3.6-4.3 s, objectives equal to 8e-8 relative.
    It is a field of XLA's debug options that backends other than the CPU's do not read. A
    setting of it in ``XLA_FLAGS`` wins (nothing is overridden).
    """
    if "xla_cpu_use_fusion_emitters" in xla_flags:
        return {}
    return {"xla_cpu_use_fusion_emitters": False}


#: :func:`compiler_options` of this process's ``XLA_FLAGS`` at import.
COMPILER_OPTIONS: dict[str, Any] = compiler_options(os.environ.get("XLA_FLAGS", ""))


def jit(function: Callable | None = None, **kwargs: Any) -> Any:
    """``jax.jit`` with :data:`COMPILER_OPTIONS` (usable as ``@jit`` or ``@jit(...)``).

    JAX takes compiler options on top-level programs only, so a call made while tracing
    (inside another ``jit``, ``grad`` or ``vmap``) goes to a plain ``jax.jit`` of the same
    function instead, and is compiled as part of its caller."""
    if function is None:
        return partial(jit, **kwargs)
    return _Program(function, kwargs)


def _clean() -> bool:
    return True


#: Compiler options of a compile meant for the store after JAX's cache (on disk or in memory)
#: answered the first: an XLA option set to its default (the same code, another cache key).
STORE_VARIANT: dict[str, Any] = {"xla_cpu_enable_fast_math": False}


class _Loaded:
    """A program loaded from the :func:`program_store`; ``proven`` once a call of it has run
    in this process (see :meth:`_Program._first_run`)."""

    __slots__ = ("executable", "proven")

    def __init__(self, executable: Any):
        self.executable = executable
        self.proven = False


class _Unkeyed(Exception):
    """A call whose program cannot be named across processes (it runs through ``jax.jit``)."""


#: Bumped when the layout of a stored program changes.
STORE_FORMAT = 1
_PROGRAMS: weakref.WeakSet[_Program] = weakref.WeakSet()
#: Bumped by :func:`clear_programs`.
_GENERATION = [0]


class _Program:
    """A function jitted twice: with :data:`COMPILER_OPTIONS` when called from Python, plain
    when called under a trace (see :func:`jit`); a call from Python runs a compiled program
    from the :func:`program_store` when there is one (see :func:`program_store`)."""

    def __init__(self, function: Callable, kwargs: dict[str, Any]):
        import jax

        self.top = jax.jit(function, compiler_options=COMPILER_OPTIONS, **kwargs)
        self.nested = jax.jit(function, **kwargs)
        self._tracer = jax.core.Tracer
        self._leaves = jax.tree_util.tree_leaves
        try:  # also a call on constants inside the user's jit (no tracer among the arguments)
            from jax._src.core import trace_state_clean
        except ImportError:  # a JAX without it: tracer arguments are still caught
            trace_state_clean = _clean
        self._clean = trace_state_clean
        from jax._src.config import trace_context

        self._context = trace_context  # the configuration that tracing depends on, as jit keys it
        static = kwargs.get("static_argnames", ())
        self._static = (static,) if isinstance(static, str) else tuple(static)
        names = list(inspect.signature(function).parameters)
        self._static_positions = frozenset(names.index(n) for n in self._static if n in names)
        self._name = f"{function.__module__}.{function.__qualname__}"
        self._loaded: dict[Any, Any] = {}  # compiled programs, or _Loaded ones
        self._first_calls: dict[Any, threading.Lock] = {}  # per key
        self._warmed: set[Any] = set()  # keys warmed without the store (jax.jit holds them)
        _PROGRAMS.add(self)
        update_wrapper(self, function)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        traced = not self._clean() or any(
            isinstance(leaf, self._tracer) for leaf in self._leaves((args, kwargs))
        )
        if traced:
            return self.nested(*args, **kwargs)
        store = program_store()
        if store is None:  # (jax.jit compiles a program once for threads that call it at once)
            return self.top(*args, **kwargs)
        try:
            key, dynamic = self._key(args, kwargs)
        except Exception:  # noqa: BLE001 (placed arrays, or bad input: jax.jit says what)
            return self.top(*args, **kwargs)
        return self._run(store, key, self._ready(store, key, args, kwargs), args, kwargs, dynamic)

    def _run(
        self,
        store: str,
        key: Any,
        program: Any,
        args: tuple,
        kwargs: dict,
        dynamic: tuple[tuple, dict],
    ) -> Any:
        """Run the call with ``program`` (compiled here, or loaded from the store: the first
        call of a loaded one checks it, see :meth:`_first_run`)."""
        if type(program) is not _Loaded:
            return program(*dynamic[0], **dynamic[1])
        if program.proven:
            return program.executable(*dynamic[0], **dynamic[1])
        return self._first_run(store, key, program, args, kwargs, dynamic)

    def _first_run(
        self,
        store: str,
        key: Any,
        loaded: _Loaded,
        args: tuple,
        kwargs: dict,
        dynamic: tuple[tuple, dict],
    ) -> Any:
        """A call of a loaded program that has not run yet in this process. One that fails to
        run (``JaxRuntimeError``, as XLA's incomplete copies fail with ``NOT_FOUND``) is
        compiled again, without the store (stored anew where it can be), unless another thread
        has put another program in its place meanwhile; the call then runs with that program,
        and an error it raises too is the caller's."""
        import jax

        try:  # (an executable's failure shows when its outputs are ready)
            output = jax.block_until_ready(loaded.executable(*dynamic[0], **dynamic[1]))
        except jax.errors.JaxRuntimeError as error:
            _log.debug("stored program %s does not run: %s", self._name, error)
            with self._first_calls.setdefault(key, threading.Lock()):
                current = self._loaded.get(key)
                if current is None or (type(current) is _Loaded and not current.proven):
                    generation = _GENERATION[0]
                    current = self._load_or_compile(store, key, args, kwargs, load=False)
                    if generation == _GENERATION[0]:
                        self._loaded[key] = current
            return self._run(store, key, current, args, kwargs, dynamic)
        loaded.proven = True
        return output

    def warm(self, *args: Any, **kwargs: Any) -> None:
        """Make ready the program of this call (load it from the :func:`program_store`, or
        compile it, and store it) without waiting for the call: on another thread while the
        caller works on, the compile of a later stage overlaps the work of this one. A no-op
        once the program is ready, and once a stop has been asked for
        (:func:`sostiae_jax.interrupt.request`, Ctrl-C); a later call of the program waits for
        a warm-up under way instead of compiling it again. Without the store, making it ready
        runs the call once (jax.jit compiles on a call); the output is dropped. A call that
        cannot be keyed is left to the call itself; an error while compiling is raised."""
        import jax

        from .interrupt import requested

        if requested():
            return
        try:
            key, _ = self._key(args, kwargs)
        except Exception:  # noqa: BLE001 (placed arrays, or bad input: the call says what)
            return
        store = program_store()
        if store is not None:
            self._ready(store, key, args, kwargs)
            return
        if key in self._warmed:
            return
        with self._first_calls.setdefault(key, threading.Lock()):
            if key not in self._warmed:  # (jax.jit compiles once for threads calling at once)
                generation = _GENERATION[0]
                jax.block_until_ready(self.top(*args, **kwargs))
                if generation == _GENERATION[0]:  # not cleared meanwhile (clear_programs)
                    self._warmed.add(key)

    def _ready(self, store: str, key: Any, args: tuple, kwargs: dict) -> Any:
        """The compiled program of ``key``, loaded or compiled now
        (:meth:`_load_or_compile`). A program made ready while :func:`clear_programs` ran is
        used but not kept."""
        compiled = self._loaded.get(key)
        if compiled is not None:
            return compiled
        # one thread compiles (or loads) a program; others calling it meanwhile wait for it
        # instead of compiling and storing it again (the runner tunes chunks on threads, and
        # warms the programs of a chunk's later stages on another)
        with self._first_calls.setdefault(key, threading.Lock()):
            compiled = self._loaded.get(key)
            if compiled is not None:
                return compiled
            generation = _GENERATION[0]
            compiled = self._load_or_compile(store, key, args, kwargs)
            if generation == _GENERATION[0]:
                self._loaded[key] = compiled
            return compiled

    def _key(self, args: tuple, kwargs: dict) -> tuple[Any, tuple[tuple, dict]]:
        """``(key, (dynamic args, dynamic kwargs))``: the key names the compiled program of this
        call (the dynamic arguments' tree and types, the static ones' values, JAX's tracing
        configuration), as ``jax.jit`` would; the dynamic arguments are what that program is
        called with."""
        import jax

        statics = tuple((i, a) for i, a in enumerate(args) if i in self._static_positions)
        statics += tuple(sorted((k, v) for k, v in kwargs.items() if k in self._static))
        dynamic_args = tuple(a for i, a in enumerate(args) if i not in self._static_positions)
        dynamic_kwargs = {k: v for k, v in kwargs.items() if k not in self._static}
        leaves, tree = jax.tree_util.tree_flatten((dynamic_args, dynamic_kwargs))
        types = []
        for leaf in leaves:
            if isinstance(leaf, jax.Array) and leaf.sharding.device_set != _default_devices():
                raise _Unkeyed  # placed by the caller: leave the placement to jax.jit
            types.append(jax.typeof(leaf))
        return (tree, tuple(types), statics, self._context()), (dynamic_args, dynamic_kwargs)

    def _load_or_compile(
        self,
        store: str,
        key: Any,
        args: tuple,
        kwargs: dict,
        load: bool = True,
    ) -> Any:
        """The compiled program of ``key``: from the store (unless not ``load``; a
        :class:`_Loaded`, checked by its first call, see :meth:`_first_run`), else lowered and
        compiled as ``jax.jit`` would and stored if it can be (:func:`_store`). A program
        meant for the store is not written to JAX's persistent cache as well
        (:func:`_compile`); one the store cannot take (a custom call outside LAPACK, see
        :func:`_prepare_targets`) is compiled through JAX's cache as usual."""
        from jax.experimental import serialize_executable

        tree, types, statics, context = key
        settings = [type(v).__name__ if " at 0x" in repr(v) else repr(v) for v in context]
        name = repr((self._name, str(tree), [repr(t) for t in types], statics, settings))
        if " at 0x" in name:  # a static argument or a pytree node without a stable repr
            return self.top.lower(*args, **kwargs).compile()
        digest = hashlib.sha256(f"{_environment()}|{name}".encode()).hexdigest()
        path = os.path.join(store, f"{digest}.program")
        try:
            if not load:
                raise FileNotFoundError(path)
            with open(path, "rb") as file:
                payload, out_tree, targets = pickle.load(file)
            _prepare_targets(targets)
            return _Loaded(serialize_executable.deserialize_and_load(payload, tree, out_tree))
        except FileNotFoundError:
            pass
        except Exception as error:  # noqa: BLE001 (a stale or damaged file: compile again)
            _log.debug("stored program %s not loaded: %s", path, error)
        lowered = self.top.lower(*args, **kwargs)
        targets = sorted(set(_CUSTOM_CALL.findall(lowered.as_text())))
        try:
            _prepare_targets(targets)  # refuses a target a new process might not have ready
        except ValueError as error:
            _log.debug("program %s not storable: %s", path, error)
            return lowered.compile()
        compiled, fresh = _compile(lowered, None)
        storable = compiled
        if not fresh:  # JAX's cache (or its memory) answered: not storable, see _store
            storable, fresh = _compile(lowered, STORE_VARIANT)
            if not fresh:
                return compiled
        try:
            _store(path, storable, targets)
        except Exception as error:  # noqa: BLE001 (the next process compiles it again)
            _log.debug("program %s not stored: %s", path, error)
        return storable

    def lower(self, *args: Any, **kwargs: Any) -> Any:
        return self.top.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return self.top._cache_size() + len(self._loaded)  # type: ignore[attr-defined]


_log = logging.getLogger(__name__)
_CUSTOM_CALL = re.compile(r"custom_call @([\w.$-]+)")


def _prepare_targets(targets: list[str]) -> None:
    """Make ready the library functions that a stored program calls (XLA custom calls).

    jaxlib binds its LAPACK kernels when the first program that needs one is lowered, so a
    process that loads such a program without lowering anything would call through unset
    pointers (a segmentation fault, measured with ``jnp.linalg.solve``). Any other target is
    refused (``ValueError``): the program is then compiled as JAX does."""
    if any(not target.startswith("lapack_") for target in targets):
        raise ValueError(f"custom calls outside LAPACK: {targets}")
    if targets:
        from jax._src.lax import linalg

        linalg.initialize_lapack()


def _compile(lowered: Any, options: dict[str, Any] | None) -> tuple[Any, bool]:
    """``(lowered.compile(options), fresh)``: fresh if XLA compiled it just now, not JAX's
    persistent cache or its in-memory one (as JAX's monitoring events tell). JAX's cache is
    read but not written (:func:`_no_cache_write`): the store keeps the program, and an
    executable that JAX's cache answers cannot be stored anyway."""
    _compiles.hit = _compiles.backend = False
    with _no_cache_write():
        compiled = lowered.compile(compiler_options=options)
    return compiled, _compiles.backend and not _compiles.hit


def _no_cache_write() -> Any:
    """A context in which this thread's compiles are not written to JAX's persistent cache
    (its minimum compile time for an entry set to infinity, for this thread only). Writing
    took a cold 264-case run 0.18-0.24 s for programs the store keeps as well
    (``benchmarks/README.md``). A JAX without that thread-local setting writes as before."""
    try:
        from jax._src import config

        setting = config.persistent_cache_min_compile_time_secs
        if isinstance(setting, config.State):
            return setting(math.inf)
    except Exception:  # noqa: BLE001 (a private setting: any other JAX writes as before)
        pass
    return contextlib.nullcontext()


def _store(path: str, compiled: Any, targets: list[str]) -> None:
    """Write ``compiled`` (and the XLA custom calls it makes, ``targets``) to ``path``.

    XLA's CPU executables do not always survive the round trip: one that JAX loaded from its
    persistent cache serialises without the code of its kernels (its copy fails with
    ``NOT_FOUND: Function ... not found``, jax 0.10.2). Only programs that XLA has just
    compiled are offered here (:func:`_compile`); the first call of a loaded program catches
    any other (:meth:`_Program._first_run`). Loading the copy back here to run it cost a cold
    264-case run 0.31-0.35 s (``benchmarks/README.md``)."""
    from jax.experimental import serialize_executable

    payload, _, out_tree = serialize_executable.serialize(compiled)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    temporary = f"{path}.{os.getpid()}.{threading.get_ident()}.tmp"
    with open(temporary, "wb") as file:
        pickle.dump((payload, out_tree, targets), file, pickle.HIGHEST_PROTOCOL)
    os.replace(temporary, path)  # atomic: a reader sees the whole file or none


_compiles = threading.local()
_listening: list[bool] = []


def _on_event(event: str, *_: Any, **__: Any) -> None:
    """JAX's monitoring events: note, per thread, a compile answered by the persistent cache
    and one that reached XLA (or that cache)."""
    if event == "/jax/compilation_cache/cache_hits":
        _compiles.hit = True
    elif event == "/jax/core/compile/backend_compile_duration":
        _compiles.backend = True


def clear_programs() -> None:
    """Drop every compiled program held in this process: JAX's caches and the programs loaded
    from the :func:`program_store`."""
    import jax

    _GENERATION[0] += 1  # a program being made ready meanwhile is not kept (_Program._ready)
    for program in list(_PROGRAMS):
        program._loaded.clear()
        program._first_calls.clear()
        program._warmed.clear()
    jax.clear_caches()


def tracing_context() -> Any:
    """The calling thread's JAX configuration that tracing depends on (part of every
    program's key, as jax.jit keys it): a thread that warms programs for another compares
    theirs (``runner._compiled_ahead``)."""
    from jax._src.config import trace_context

    return trace_context()


_devices: list[frozenset] = []


def _default_devices() -> frozenset:
    if not _devices:
        import jax

        _devices.append(frozenset(jax.devices()[:1]))
    return _devices[0]


_environments: list[str] = []


def _environment() -> str:
    """What a stored program depends on besides its own call (and the tracing configuration,
    part of the call's key): the package's source, JAX and XLA (versions, flags, options) and
    this machine's CPU, all fixed for a process."""
    if not _environments:
        import jax
        import jaxlib

        source = hashlib.sha256()
        package = os.path.dirname(os.path.abspath(__file__))
        for root, folders, files in os.walk(package):
            folders.sort()
            for name in sorted(files):
                if name.endswith(".py"):
                    with open(os.path.join(root, name), "rb") as file:
                        source.update(name.encode() + b"\0" + file.read())
        device = jax.devices()[0]
        _environments.append(
            repr(
                (
                    STORE_FORMAT,
                    source.hexdigest(),
                    jax.__version__,
                    jaxlib.__version__,
                    device.platform,
                    device.device_kind,
                    device.client.platform_version,
                    len(jax.devices()),
                    COMPILER_OPTIONS,
                    os.environ.get("XLA_FLAGS", ""),
                    _cpu(),
                )
            )
        )
    return _environments[0]


def _cpu() -> str:
    """This machine's processor and its instruction-set flags (XLA's CPU code is compiled for
    them): a stored program is never loaded on another kind of machine sharing the store."""
    try:
        with open("/proc/cpuinfo") as file:
            lines = [line for line in file if line.startswith(("model name", "flags", "Features"))]
        return hashlib.sha256("".join(sorted(set(lines))).encode()).hexdigest()
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


_OFF = {"0", "off", "false", "no"}


def _jax_cache_dir() -> str | None:
    import jax

    return getattr(jax.config, "jax_compilation_cache_dir", None)


def program_store() -> str | None:
    """Where the package's compiled programs are kept between processes, or ``None``.

    JAX's persistent compilation cache saves the compile, but a process still traces and
    lowers each program before the cache can answer (2-3 s of a 264-case run with a warm
    cache). The store keeps each compiled program (``jax.experimental.serialize_executable``)
    under a key of what JAX would trace it from: the call's argument types and static values,
    the package's source, the versions and flags of JAX and XLA, and the machine's CPU. It
    lives in ``programs/`` of JAX's persistent cache directory and is on whenever that cache is
    (``SOSTIAE_JAX_CACHE_DIR``), on the CPU backend (where the round trip was checked);
    ``SOSTIAE_JAX_PROGRAM_STORE=0`` turns it off alone. Like JAX's cache it loads what it
    finds there: keep the directory your own.

    The first call of a program loaded from the store checks it: one that does not run is
    compiled again and stored anew (:meth:`_Program._first_run`). A program meant for the
    store is not written to JAX's cache as well (:func:`_compile`); a call that cannot be
    keyed, or a program the store refuses, goes through JAX's cache as any ``jax.jit``. After
    a change to the package every program is compiled once again, also where JAX's cache
    still has it (from an older version of the package): an executable loaded from that
    cache cannot be stored, so the program is compiled anew under :data:`STORE_VARIANT`.
    Measured by ``benchmarks/program_store.py`` (2026-12-15, 2-core Xeon VM, jax 0.10.2): a
    warm-cache ``tune-batch`` of the 264-case grid 7.0-7.5 s without the store, 4.9-5.0 s
    with it (38 mixed plants: 9.9-11.0 s, 4.1-4.5 s); writing cost a cold process 0.5-1.7 s
    then, when each program was also loaded back and written to JAX's cache (2026-12-16:
    serialising 0.12-0.14 s for the 264-case grid's five programs).
    """
    import jax

    cache = _jax_cache_dir()
    switch = os.environ.get("SOSTIAE_JAX_PROGRAM_STORE", "1").strip().lower()
    if not cache or switch in _OFF or jax.default_backend() != "cpu":
        return None
    return os.path.join(cache, "programs")


def configure_jax() -> None:
    """Apply the settings above; safe to call more than once."""
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = os.environ.get("SOSTIAE_JAX_CPU_DEVICES")
    if wanted and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(wanted)}"
    import jax

    jax.config.update("jax_enable_x64", True)
    if not _listening:
        jax.monitoring.register_event_listener(_on_event)
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        _listening.append(True)
    cache = os.environ.get(
        "SOSTIAE_JAX_CACHE_DIR",
        os.path.join(os.path.expanduser("~"), ".cache", "sostiae-jax", "xla"),
    )
    if cache and not getattr(jax.config, "jax_compilation_cache_dir", None):
        try:
            os.makedirs(cache, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        except OSError:
            pass  # a read-only home only costs compile time


#: Fraction of the kernel's ``vm.max_map_count`` at which :func:`relieve_map_pressure` acts.
MAP_FRACTION = 0.5

_map_limit: list[int | None] = []


def _max_map_count() -> int | None:
    """The kernel's limit on memory maps per process (Linux), read once; None elsewhere."""
    if not _map_limit:
        try:
            with open("/proc/sys/vm/max_map_count") as file:
                _map_limit.append(int(file.read()))
        except (OSError, ValueError):
            _map_limit.append(None)
    return _map_limit[0]


def _map_count() -> int:
    with open("/proc/self/maps", "rb") as file:
        return file.read().count(b"\n")


def relieve_map_pressure() -> bool:
    """Drop JAX's compiled executables when this process nears its memory-map limit.

    XLA's CPU backend maps each compiled program's code in many small pieces (about 500 maps
    per set of chunk shapes here) and never unmaps them while the program is cached; Linux
    allows 65530 maps per process by default, and past it the next program loaded crashes the
    process (a segmentation fault inside XLA, not an exception). A long session that tunes
    many differently shaped batches (a notebook, a sweep over horizons, a test suite) reaches
    it. So before each chunk the runner calls this: above :data:`MAP_FRACTION` of the limit it
    calls ``jax.clear_caches()``, and the next programs are compiled again or loaded from the
    persistent cache. Returns whether it cleared; a no-op off Linux.
    """
    limit = _max_map_count()
    if limit is None:
        return False
    try:
        count = _map_count()
    except OSError:
        return False
    if count < MAP_FRACTION * limit:
        return False
    import gc

    clear_programs()
    gc.collect()
    logging.getLogger("sostiae_jax.runner").info(
        "%d of %d memory maps in use: cleared JAX's compiled programs", count, limit
    )
    return True
