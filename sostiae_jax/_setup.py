"""JAX set-up done once at import: 64-bit floats and one CPU device per core.

``--xla_force_host_platform_device_count`` is only added when the user has not set it and JAX
has not started yet, so the batch can be sharded over every core (see :mod:`sostiae_jax.shard`).
Set ``SOSTIAE_JAX_CPU_DEVICES=1`` to opt out.

Compiles of the tuner take seconds on a CPU, so unless the user has configured JAX's persistent
compilation cache, it is kept in ``$SOSTIAE_JAX_CACHE_DIR`` (default
``~/.cache/sostiae-jax/xla``); a second command-line run then starts in well under a second.
Set ``SOSTIAE_JAX_CACHE_DIR=""`` to turn it off.
"""

from __future__ import annotations

import os


def configure_jax() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    wanted = os.environ.get("SOSTIAE_JAX_CPU_DEVICES")
    if "xla_force_host_platform_device_count" not in flags:
        count = int(wanted) if wanted else (os.cpu_count() or 1)
        if count > 1:
            os.environ["XLA_FLAGS"] = (
                f"{flags} --xla_force_host_platform_device_count={count}".strip()
            )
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
