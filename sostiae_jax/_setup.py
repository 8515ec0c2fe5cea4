"""JAX set-up done once at import: 64-bit floats and a persistent compilation cache.

Compiles of the tuner take seconds on a CPU, so unless the user has configured JAX's persistent
compilation cache, it is kept in ``$SOSTIAE_JAX_CACHE_DIR`` (default
``~/.cache/sostiae-jax/xla``); a second command-line run then skips most compiles.
Set ``SOSTIAE_JAX_CACHE_DIR=""`` to turn it off.

Several CPU devices are *not* forced by default: one XLA CPU computation already uses more than
one core, and on a 2-core machine two forced host devices running at once were seen to deadlock
with jax 0.10 (see ``benchmarks/README.md``). ``SOSTIAE_JAX_CPU_DEVICES=N`` asks for N host
devices (it sets ``--xla_force_host_platform_device_count`` if ``XLA_FLAGS`` does not already).
"""

from __future__ import annotations

import os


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
