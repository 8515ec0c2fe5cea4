"""The front door: :func:`tune` for one case, :func:`tune_batch` and :func:`tune_cases` for many,
:func:`evaluate` for gains you already have.

Arguments are validated here, once (:mod:`sostiae_jax.case`); the work is done by the runner
(:mod:`sostiae_jax.runner`), the search (:mod:`sostiae_jax.search`) and the report
(:mod:`sostiae_jax.report`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np

from ._setup import relieve_map_pressure
from .batching import Problem, make_chunk, plan_chunks, prepare
from .case import CASE_OPTIONS, Case, TuneOptions, make_case, split_options
from .plant import Plant, PlantLike
from .report import report_chunk
from .result import BatchResult, TuneResult
from .runner import OnChunk, problems_of, tune_problems
from .search import SearchOutcome

__all__ = ["evaluate", "evaluate_cases", "tune", "tune_batch", "tune_cases"]


def tune_cases(
    cases: Sequence[Case],
    options: TuneOptions | None = None,
    *,
    progress: bool = False,
    on_chunk: OnChunk | None = None,
    workers: int = 1,
    worker_env: Sequence[dict[str, str]] | None = None,
    executor: Executor | None = None,
    threads: int | None = None,
) -> BatchResult:
    """Tune validated :class:`~sostiae_jax.case.Case` objects in as few compiled calls as
    possible; results in the order of ``cases``.

    ``on_chunk(indices, results)`` is called once per finished chunk with the indices (into
    ``cases``) it finished. ``workers > 1`` tunes chunks in that many spawned processes (one
    environment each with ``worker_env``, e.g. ``[{"CUDA_VISIBLE_DEVICES": str(i)} for i in
    range(4)]``); ``executor`` submits them to any ``concurrent.futures.Executor`` you own (for
    example ``distributed.Client(...).get_executor()``), which is never shut down here. In this
    process chunks run on ``threads`` threads (default :data:`sostiae_jax.runner.THREADS`, at
    most the machine's cores, one more for many small chunks; the results do not depend on
    it). See :mod:`sostiae_jax.runner`.
    """
    if options is not None and not isinstance(options, TuneOptions):
        raise ValueError(f"options: pass a TuneOptions, got {type(options).__name__}")
    for index, case in enumerate(cases):
        if not isinstance(case, Case):
            raise ValueError(
                f"cases[{index}]: {type(case).__name__} is not a Case; build cases with make_case"
            )
    results = tune_problems(
        problems_of(cases),
        options or TuneOptions(),
        progress=progress,
        on_chunk=on_chunk,
        workers=workers,
        worker_env=worker_env,
        executor=executor,
        threads=threads,
    )
    return BatchResult(results)


def _split(kwargs: dict[str, Any]) -> tuple[dict[str, Any], TuneOptions]:
    case_options = {k: kwargs.pop(k) for k in list(kwargs) if k in CASE_OPTIONS}
    return case_options, split_options(kwargs)


def tune(
    plant: PlantLike,
    ts: float | None = None,
    po: float | None = None,
    structure: str = "PID",
    *,
    objective: Callable[..., Any] | None = None,
    **kwargs: Any,
) -> TuneResult:
    """Tune one PI/PID/PIDF controller the SOSTIAE way (paper eqs. 1-4), or by another criterion.

    Minimises the trapezoidal IAE between the closed-loop unit-step response and the second-order
    target of settling time ``ts`` (s, 2 % band) and overshoot ``po`` (%), over
    ``t = 0:dt:5 ts`` (``dt`` = 0.01 s, see :mod:`sostiae_jax.grid`), with gains in
    ``[lower, upper]``; keeps the best start whose closed loop is stable.

    Args:
      plant: ``control.TransferFunction``, SISO ``control.StateSpace``, ``(num, den)``
        (highest power first) or an expression such as ``"exp(-0.5*s)/(s+1)^2"``.
      ts: settling time in seconds. po: percent overshoot in [0, 100); 0 is critically damped.
      structure: ``"PI"``, ``"PID"`` (ideal, the paper's) or ``"PIDF"`` (needs ``tf``).
      objective: a custom objective ``fn(t, y, u, y_target) -> scalar`` written in JAX, of
        one case's arrays on the reporting grid (time, plant output, controller output, target;
        for ideal PID ``u[0]`` is ``u(0+)``, after the derivative's impulse, which is not in
        ``u``); minimised by projected gradient steps with optax
        (:mod:`sostiae_jax.gradient_search`).
      tf: derivative filter time constant in seconds (PIDF).
      delay: input dead time in seconds, simulated exactly.
      target: ``(t, y)`` arrays of a target response instead of ``ts``/``po``.
      lower, upper: absolute gain bounds ``(Kp, Ki, Kd)``; default 0 and a cap of 100 in the
        normalised units of :func:`~sostiae_jax.case.gain_scale`.
      criterion: ``"iae"`` (default, eq. 4), ``"ise"`` or ``"itae"`` of ``target - y``.
      load_weight: add ``load_weight *`` the IAE after a unit load step at the plant input.
      setpoint_weight, derivative_weight: ``b``, ``c`` of the 2-DOF controller
        ``u = Kp (b r - y) + (Ki/s)(r - y) + D(s)(c r - y)``, each in [0, 1] (default 1).
      ms_max, mt_max: limits on ``max |S|`` and ``max |T|`` (exact delay), by a penalty in the
        search; u_max: a limit on the peak ``|u|`` after the unit step; noise_max: a limit on
        the PIDF's high-frequency gain ``Kp + Kd/Tf``. A result above a limit by more than 1 %
        gets a ``*_limit_exceeded`` status.
      sample_time: run the controller every ``sample_time`` seconds (backward-Euler PI/PID,
        zero-order hold on the continuous plant).
      name: a label for tables.
      **options: fields of :class:`~sostiae_jax.case.TuneOptions` (``starts``, ``seed``, ...).

    Returns:
      A :class:`~sostiae_jax.result.TuneResult`.

    >>> r = tune(([1], [1, 3, 3, 1]), ts=2.5, po=1.0)
    >>> round(r.kp, 2), round(r.ki, 2), round(r.kd, 2), round(r.iae, 3), r.stable
    (2.87, 1.17, 2.62, 0.955, True)
    """
    if objective is not None:
        kwargs["objective"] = objective
    case_options, options = _split(kwargs)
    case = make_case(plant, ts, po, structure, **case_options)
    return tune_cases([case], options)[0]


def _as_list(value: Any, count: int, name: str) -> list[Any]:
    if isinstance(value, str) or value is None or np.ndim(value) == 0:
        return [value] * count
    values = list(value)
    if len(values) != count:
        raise ValueError(f"{name}: give one value or one per plant ({count}), got {len(values)}")
    return values


def _is_one_plant(plants: Any) -> bool:
    if isinstance(plants, str | Plant):
        return True
    control = sys.modules.get("control")  # a control object implies the caller imported it
    if control is not None and isinstance(plants, control.TransferFunction | control.StateSpace):
        return True
    return isinstance(plants, tuple) and len(plants) == 2 and np.ndim(plants[0]) == 1


def tune_batch(
    plants: Sequence[PlantLike] | PlantLike,
    ts: Any,
    po: Any,
    structure: str | Sequence[str] = "PID",
    *,
    tf: Any = None,
    delays: Any = None,
    names: Sequence[str] | None = None,
    progress: bool = False,
    workers: int = 1,
    executor: Executor | None = None,
    threads: int | None = None,
    objective: Callable[..., Any] | None = None,
    **kwargs: Any,
) -> BatchResult:
    """Tune every plant against every spec in one batched, compiled call.

    ``ts`` and ``po`` are broadcast against each other with NumPy rules (pass a meshgrid for a
    full design grid); the cases are all plants x all specs, plant-major: case
    ``i * n_specs + j`` is plant ``i`` with spec ``j``. ``structure``, ``tf``, ``delays`` and
    ``names`` take one value or one per plant; every other case option of :func:`tune` one
    value for all. ``workers``, ``executor``, ``threads``: see :func:`tune_cases`.

    >>> batch = tune_batch([([1], [1, 1]), ([1], [1, 2, 1])], ts=2.5, po=[1.0, 5.0])
    >>> len(batch), batch.kp.shape, [r.po for r in batch]
    (4, (4,), [1.0, 5.0, 1.0, 5.0])
    """
    if objective is not None:
        kwargs["objective"] = objective
    for key in ("delay", "name"):
        if key in kwargs:
            raise ValueError(f"{key}: tune_batch takes {key}s= (one per plant or one for all)")
    case_options, options = _split(kwargs)
    plant_list = [plants] if _is_one_plant(plants) else list(plants)  # type: ignore[arg-type]
    if not plant_list:
        raise ValueError("plants: give at least one plant")
    try:
        ts_arr, po_arr = np.broadcast_arrays(
            np.asarray(ts, dtype=float), np.asarray(po, dtype=float)
        )
    except (TypeError, ValueError):
        raise ValueError("ts, po: give numbers whose shapes broadcast (or a scalar)") from None
    specs = list(zip(ts_arr.ravel().tolist(), po_arr.ravel().tolist(), strict=True))
    count = len(plant_list)
    structures = _as_list(structure, count, "structure")
    tfs = _as_list(tf, count, "tf")
    delay_list = _as_list(delays, count, "delays")
    name_list = _as_list(names if names is not None else "", count, "names")
    cases = [
        make_case(p, t, o, s, tf=f, delay=d, name=n, **case_options)
        for p, s, f, d, n in zip(plant_list, structures, tfs, delay_list, name_list, strict=True)
        for t, o in specs
    ]
    return tune_cases(
        cases, options, progress=progress, workers=workers, executor=executor, threads=threads
    )


def evaluate(
    plant: PlantLike,
    kp: float,
    ki: float,
    kd: float = 0.0,
    *,
    ts: float | None = None,
    po: float | None = None,
    structure: str = "PID",
    **case_options: Any,
) -> TuneResult:
    """Every figure of :func:`tune` for given gains, without optimising (e.g. pidtune's gains).

    ``ts``/``po`` (or ``target``) set the target and the horizon, and any case option of
    :func:`tune` (``criterion``, ``sample_time``, ...) applies, as there.

    >>> r = evaluate(([1], [1, 3, 3, 1]), 2.1751, 0.8474, 1.3958, ts=2.5, po=1.0)
    >>> round(r.iae, 4)
    1.2993
    """
    unknown = [k for k in case_options if k not in CASE_OPTIONS]
    if unknown:
        raise ValueError(
            f"{unknown[0]}: not an argument of evaluate; valid: ts, po, structure, "
            f"{', '.join(CASE_OPTIONS)}"
        )
    case = make_case(plant, ts, po, structure, **case_options)
    return evaluate_cases([case], np.array([[kp, ki, kd]], dtype=np.float64))[0]


def evaluate_cases(cases: Sequence[Case], gains: Any) -> BatchResult:
    """Figures for given absolute gains ``(len(cases), 3)`` on each case's reporting grid."""
    try:
        gains = np.asarray(gains, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("gains: need numbers, an array of shape (cases, 3) (Kp, Ki, Kd)") from None
    if gains.shape != (len(cases), 3) or not np.all(np.isfinite(gains)):
        raise ValueError(f"gains: need a finite array of shape ({len(cases)}, 3) (Kp, Ki, Kd)")
    options = TuneOptions()
    prepared = [prepare(Problem((case,)), options) for case in cases]
    results: list[Any] = [None] * len(cases)
    for indices in plan_chunks(prepared, options.chunk_size):
        relieve_map_pressure()
        chunk = make_chunk([prepared[i] for i in indices], options.chunk_size)
        theta = np.zeros((chunk.size, 3))
        theta[: len(indices)] = gains[indices] / chunk.scale[: len(indices)]
        outcome = SearchOutcome(theta, np.ones(chunk.size, dtype=bool), 0)
        for index, result in zip(
            indices, report_chunk(chunk, outcome, options, starts=0), strict=True
        ):
            results[index] = result
    return BatchResult(results)
