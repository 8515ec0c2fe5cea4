"""JAX set-up done once at import: 64-bit floats and a persistent compilation cache.

Compiles of the tuner take seconds on a CPU, so unless the user has configured JAX's persistent
compilation cache, it is kept in ``$SOSTIAE_JAX_CACHE_DIR`` (default
``~/.cache/sostiae-jax/xla``); a second command-line run then skips most compiles.
Set ``SOSTIAE_JAX_CACHE_DIR=""`` to turn it off.

The package's own programs are compiled with :data:`COMPILER_OPTIONS` (through :func:`jit`, for
those programs only: a user's other JAX programs are untouched).

Several CPU devices are *not* forced by default: one XLA CPU computation already uses more than
one core, and on a 2-core machine two forced host devices running at once were seen to deadlock
with jax 0.10 (see ``benchmarks/README.md``). ``SOSTIAE_JAX_CPU_DEVICES=N`` asks for N host
devices (it sets ``--xla_force_host_platform_device_count`` if ``XLA_FLAGS`` does not already).
"""

from __future__ import annotations

import os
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


class _Program:
    """A function jitted twice: with :data:`COMPILER_OPTIONS` when called from Python, plain
    when called under a trace (see :func:`jit`)."""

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
        update_wrapper(self, function)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        traced = not self._clean() or any(
            isinstance(leaf, self._tracer) for leaf in self._leaves((args, kwargs))
        )
        return (self.nested if traced else self.top)(*args, **kwargs)

    def lower(self, *args: Any, **kwargs: Any) -> Any:
        return self.top.lower(*args, **kwargs)

    def _cache_size(self) -> int:
        return self.top._cache_size()  # type: ignore[attr-defined]


def configure_jax() -> None:
    """Apply the settings above; safe to call more than once."""
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = os.environ.get("SOSTIAE_JAX_CPU_DEVICES")
    if wanted and "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={int(wanted)}"
    import jax

    jax.config.update("jax_enable_x64", True)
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
    import logging

    import jax

    jax.clear_caches()
    gc.collect()
    logging.getLogger("sostiae_jax.runner").info(
        "%d of %d memory maps in use: cleared JAX's compiled programs", count, limit
    )
    return True
