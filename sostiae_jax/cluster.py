"""Batches and sweeps on a Dask cluster: :func:`connect` to a scheduler, then
``tune_cases(cases, executor=client.get_executor(pure=False))``; the command line's
``--scheduler ADDRESS`` does both.

Dask ``distributed`` is an optional extra (``pip install "sostiae-jax[dask]"``); this module
imports it only inside its functions. The package has no pool or protocol of its own beyond
one machine: the runner (:mod:`sostiae_jax.runner`) submits chunks to any
``concurrent.futures.Executor`` and streams the results back as they finish. With Dask:

- **Executor.** ``client.get_executor(pure=False)``. The default ``pure=True`` gives identical
  submissions one key, so the result *and the failure* of an earlier identical chunk are
  reused (a chunk whose worker died too often stays failed when resubmitted). The package never
  shuts down an executor or a client it was given.
- **Faults.** A worker that dies mid-chunk (killed, out of memory) is replaced by its nanny
  and Dask reruns the chunk elsewhere, up to ``distributed.scheduler.allowed-failures`` times
  (default 3, then ``KilledWorker``); the run sees one result per chunk, so ``on_chunk`` is
  called once per chunk and no row is lost or written twice. A case that fails (no stable
  controller, ...) is a status in its row, never an exception.
- **Workers are processes and start fresh.** Give each worker one thread
  (``--nthreads 1``, ``threads_per_worker=1``): XLA uses the cores of its process itself, and a
  chunk is already a batch. Keep ``distributed.worker.multiprocessing-method`` at its default,
  ``spawn``; never ``fork`` a process in which JAX has started (its thread pools do not survive
  a fork). Each worker compiles a program the first time it meets a chunk shape and reuses it
  for every later chunk of that shape (the runner pads chunks to few shapes;
  ``SOSTIAE_JAX_CACHE_DIR``, the persistent compilation cache, can be a directory shared by
  the workers so that compiles are paid once per cluster).
- **The environment belongs to whoever starts the workers** (``tune_cases(worker_env=...)``
  works for ``workers=N`` only). JAX reads ``JAX_PLATFORMS`` when it is imported and
  ``XLA_FLAGS`` / ``CUDA_VISIBLE_DEVICES`` when its backend starts, both in the worker and
  only after the worker process has started, so any of these reaches it:

  - one machine: ``LocalCluster(n_workers=2, threads_per_worker=1,
    env={"JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false
    intra_op_parallelism_threads=1"})`` (the same ``env=`` for every worker);
  - ``dask worker``: export the variables in the shell that starts it, or set the Dask config
    ``distributed.nanny.environ`` (e.g. ``DASK_DISTRIBUTED__NANNY__ENVIRON='{"JAX_PLATFORMS":
    "cuda"}'`` or a YAML file); variables already in the nanny's environment win over it;
  - dask-jobqueue: ``SLURMCluster(..., job_script_prologue=["export JAX_PLATFORMS=cuda",
    "export XLA_PYTHON_CLIENT_PREALLOCATE=false"], job_extra_directives=["--gres=gpu:1"])``
    (the batch system sets ``CUDA_VISIBLE_DEVICES`` for the job's GPU).

  One worker per device: a worker sees one GPU through its own ``CUDA_VISIBLE_DEVICES`` (one
  ``dask worker`` per GPU, or a job per GPU); the lanes of a chunk are not sharded over devices.
  :func:`describe_workers` shows what each worker got.
- **Workers must import this package**, the same version as the client (tasks refer to
  ``sostiae_jax.runner`` by name): install it in the workers' environment.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import socket
import threading
from typing import Any

__all__ = ["connect", "describe_workers", "worker_state", "EXTRA"]

#: How to install what this module needs.
EXTRA = 'pip install "sostiae-jax[dask]"'

#: Environment variables that decide how JAX runs in a worker (shown by :func:`worker_state`).
JAX_ENVIRONMENT = (
    "JAX_PLATFORMS",
    "XLA_FLAGS",
    "CUDA_VISIBLE_DEVICES",
    "XLA_PYTHON_CLIENT_PREALLOCATE",
    "SOSTIAE_JAX_CACHE_DIR",
)

_HOST_PORT = re.compile(r"^\[?[A-Za-z0-9_.:-]+?\]?:\d+$")


def _require_distributed(name: str) -> Any:
    try:
        import distributed
    except ImportError:
        raise ValueError(
            f"{name}: Dask is not installed; install the optional extra with {EXTRA}"
        ) from None
    return distributed


def _address(spec: str, name: str) -> str:
    """A scheduler address from ``spec``: an address (``tcp://host:8786``, ``host:8786``) or the
    path of a scheduler file (``dask scheduler --scheduler-file``, JSON with ``address``)."""
    if "://" in spec:
        return spec
    if not os.path.exists(spec):
        if _HOST_PORT.match(spec):
            return f"tcp://{spec}"
        raise ValueError(
            f"{name} {spec}: no such scheduler file, and not an address like tcp://host:8786"
        )
    try:
        with open(spec, encoding="utf-8") as stream:
            text = stream.read()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{name} {spec}: cannot read the scheduler file ({error})") from None
    try:
        data = json.loads(text)
    except ValueError:
        raise ValueError(
            f"{name} {spec}: not a Dask scheduler file (not JSON; "
            "it is written by dask scheduler --scheduler-file)"
        ) from None
    address = data.get("address") if isinstance(data, dict) else None
    if not isinstance(address, str) or "://" not in address:
        raise ValueError(
            f"{name} {spec}: not a Dask scheduler file (no 'address' like tcp://host:8786)"
        )
    return address


def _refused(address: str, timeout: float) -> str | None:
    """For a TCP address, why nothing listens there (at once, without Dask's retries)."""
    scheme, _, rest = address.partition("://")
    if scheme not in ("tcp", "tls"):
        return None
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return None
    except ValueError:
        return "not an address like tcp://host:8786"
    except socket.gaierror as error:
        return f"unknown host ({error.strerror})"
    except TimeoutError:
        return f"no answer within {timeout:g} s"
    except OSError as error:
        return f"{error.strerror or error}; is the scheduler running?"


def _identity(address: str, timeout: float, connection_args: dict[str, Any]) -> dict[str, Any]:
    """Ask ``address`` who it is over Dask's own protocol, within ``timeout`` seconds (in a
    thread of its own, so that it also works where an event loop runs, e.g. in Jupyter)."""
    from distributed.comm import connect as open_comm

    async def ask() -> Any:
        comm = await open_comm(address, timeout=timeout, **connection_args)
        try:
            await comm.write({"op": "identity", "reply": True})
            return await comm.read()
        finally:
            comm.abort()

    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["reply"] = asyncio.run(asyncio.wait_for(ask(), timeout))
        except BaseException as error:  # noqa: BLE001 - anything but a reply is "no scheduler"
            box["error"] = error

    thread = threading.Thread(target=run, name="sostiae-jax-connect", daemon=True)
    thread.start()
    thread.join(timeout + 2.0)
    if thread.is_alive():
        raise TimeoutError(f"no answer within {timeout:g} s")
    if "error" in box:
        raise box["error"]
    reply = box["reply"]
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise TypeError(f"it answered as {kind!r}, not as a Dask scheduler")
    return reply


def connect(address: str, timeout: float = 5.0, *, name: str = "address", **client_options):
    """A ``distributed.Client`` connected to the scheduler at ``address``, or a one-line
    ``ValueError`` within about ``timeout`` seconds.

    ``address`` is ``tcp://host:8786`` (``host:8786`` means tcp) or the path of a scheduler
    file. Before the client is made, the address is checked with a bounded handshake (Dask's
    own ``Client`` waits forever for a missing scheduler file and, with a non-Dask server on the
    port, fails with an unrelated error): nothing listening, a server that is not a Dask
    scheduler, a missing or malformed scheduler file are each a ``ValueError`` naming ``name``
    (the CLI passes ``--scheduler``). ``client_options`` go to ``distributed.Client`` (e.g.
    ``security=``). Close the client when done (``with connect(...) as client:``).

    >>> connect("nowhere.json", name="--scheduler")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: --scheduler nowhere.json: no such scheduler file, and not an address like ...
    """
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"{name}: give a scheduler address (tcp://host:8786) or scheduler file")
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, int | float)
        or not math.isfinite(timeout)
        or timeout <= 0
    ):
        raise ValueError(f"timeout={timeout!r}: give a positive number of seconds")
    spec = address.strip()
    target = _address(spec, name)
    distributed = _require_distributed(name)
    where = spec if spec == target else f"{spec} ({target})"
    why = _refused(target, timeout)
    if why is not None:
        raise ValueError(f"{name} {where}: no Dask scheduler there ({why})")
    from distributed.security import Security

    security = client_options.get("security")
    if not isinstance(security, Security):
        security = Security()
    try:
        _identity(target, timeout, security.get_connection_args("client"))
    except Exception as error:  # noqa: BLE001 - MemoryError, OSError, TimeoutError, ...
        text = str(error).strip().splitlines()[0][:120] if str(error).strip() else ""
        detail = f"{type(error).__name__}: {text}" if text else type(error).__name__
        raise ValueError(
            f"{name} {where}: no Dask scheduler answered within {timeout:g} s ({detail})"
        ) from None
    try:
        return distributed.Client(target, timeout=timeout, **client_options)
    except (OSError, TimeoutError) as error:
        raise ValueError(f"{name} {where}: could not connect a client ({error})") from None


def worker_state(names: tuple[str, ...] = ()) -> dict[str, Any]:
    """What this process runs JAX with (run in a worker by :func:`describe_workers`): its pid,
    the JAX environment variables and ``names``, JAX's backend and devices, and the number of
    compiled variants (one per chunk shape) of each of the tuner's jitted programs."""
    import jax

    from . import gauss_newton, objective

    state: dict[str, Any] = {
        "pid": os.getpid(),
        "env": {key: os.environ.get(key) for key in (*JAX_ENVIRONMENT, *names)},
    }
    try:
        state["backend"] = jax.default_backend()
        state["devices"] = [str(device) for device in jax.devices()]
    except RuntimeError as error:  # e.g. JAX_PLATFORMS=cuda on a worker without a GPU
        state["backend"] = f"error: {str(error).splitlines()[0]}"
        state["devices"] = []
    programs = {
        "objective": objective.objective,
        "linearise": objective.linearise,
        "linearise_step": gauss_newton.linearise_step,
        "simulate_runs": objective.simulate_runs,
    }
    state["programs"] = {
        name: program._cache_size()
        for name, program in programs.items()
        if hasattr(program, "_cache_size")
        # linearise alone runs for robust problems only (the default path fuses it), the
        # objective's program for them and small chunks (search.search_values, report_values)
        and (name not in ("linearise", "objective") or program._cache_size() > 0)
    }
    return state


def describe_workers(client: Any, names: tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
    """:func:`worker_state` of every worker of ``client``, by worker address: check that the
    environment arrived (``names``: more variables to show) and that programs are reused."""
    return client.run(worker_state, tuple(names))
