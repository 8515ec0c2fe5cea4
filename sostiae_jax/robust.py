"""One controller for a whole plant family: robust (multi-model) tuning, batched.

:func:`tune_robust` finds one PI/PID/PIDF for ``N`` member plants that minimises the worst
(``aggregate="max"``) or the weighted mean (``"mean"``) of the members' objectives, with every
member's loop stable. Each member is a lane of the batch, so members x specs x starts of many
robust problems run as one compiled call (:func:`tune_robust_batch`). The worst case is a
minimax problem, nonsmooth where members tie; the Gauss-Newton step solves it on the members'
linearisations through a smooth maximum refined to the true max
(:mod:`sostiae_jax.gauss_newton`).

Families come as explicit lists of plants or from an expression with named parameters
(:func:`plant_family`): ``plant_family("k*exp(-L*s)/(T*s+1)", k=(0.8, 1.25), T=(0.5, 2.0),
points=3)`` is the 27-member grid of three points per parameter; ``samples={"k": [...], ...}``
gives the members one by one instead.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor
from typing import Any

import numpy as np

from .batching import Problem
from .case import CASE_OPTIONS, make_case, split_options
from .expr import parse_expression
from .plant import Plant, PlantLike, as_plant
from .result import RobustResult
from .runner import OnChunk, tune_problems

__all__ = ["AGGREGATES", "plant_family", "tune_robust", "tune_robust_batch", "RobustBatch"]

AGGREGATES = ("max", "mean")


def _range(name: str, value: Any, points: int) -> np.ndarray:
    try:
        values = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: give a (low, high) range of numbers, e.g. {name}=(0.8, 1.25)"
        ) from None
    if values.size == 0:
        raise ValueError(f"{name}: the range is empty; give (low, high), e.g. {name}=(0.8, 1.25)")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name}: the range must be finite numbers")
    if values.size == 1:
        return values
    if values.size == 3:
        count = values[2]
        if count != int(count) or count < 1:
            raise ValueError(f"{name}: the third number of (low, high, num) must be a count >= 1")
        points = int(count)
    elif values.size != 2:
        raise ValueError(
            f"{name}: give (low, high) or (low, high, num), or use samples= for a list of values"
        )
    if values[0] > values[1]:
        raise ValueError(f"{name}={tuple(values[:2])}: the range is reversed; give (low, high)")
    return np.linspace(values[0], values[1], points) if values[0] < values[1] else values[:1]


def plant_family(
    expression: str,
    *,
    points: int = 3,
    samples: Mapping[str, Sequence[float]] | None = None,
    delay: float | None = None,
    **ranges: Any,
) -> list[Plant]:
    """The members of a family given by an expression with named parameters.

    ``ranges`` (``k=(0.8, 1.25)``; ``(low, high, num)`` for its own number of points; a single
    number for a fixed value) are expanded to a grid of ``points`` values per parameter (every
    combination); ``samples`` (``{"k": [...], "T": [...]}``
    of equal lengths) gives the members one by one instead. Each member is named by its
    parameter values. Raises a one-line ``ValueError`` for an empty or reversed range, a
    non-finite value, a parameter the expression does not know or one it needs but is not given.

    >>> [p.name for p in plant_family("k/(T*s+1)", k=(1.0, 2.0), T=0.5, points=2)]
    ['k=1, T=0.5', 'k=2, T=0.5']
    """
    if isinstance(points, bool) or not isinstance(points, int) or points < 1:
        raise ValueError(f"points={points!r}: give a positive number of points per parameter")
    if samples is not None and ranges:
        raise ValueError("samples, ranges: give parameter ranges or samples=, not both")
    given = dict(samples) if samples is not None else dict(ranges)
    if not given:
        raise ValueError("ranges: give at least one parameter range, e.g. k=(0.8, 1.25)")
    names = tuple(given)
    parsed = parse_expression(expression, names)
    unused = [n for n in names if n not in parsed.parameters]
    if unused:
        raise ValueError(
            f"{unused[0]}: not a parameter of {expression!r} (it uses "
            f"{', '.join(parsed.parameters) or 'none'})"
        )
    if samples is not None:
        columns = []
        for name in names:
            try:
                values = np.asarray(given[name], dtype=np.float64).ravel()
            except (TypeError, ValueError):
                raise ValueError(f"samples[{name!r}]: give a list of numbers") from None
            if values.size == 0 or not np.all(np.isfinite(values)):
                raise ValueError(f"samples[{name!r}]: give a non-empty list of finite numbers")
            columns.append(values)
        if len({c.size for c in columns}) != 1:
            raise ValueError("samples: every parameter needs the same number of samples")
        rows = list(zip(*columns, strict=True))
    else:
        axes = [_range(name, given[name], points) for name in names]
        rows = list(itertools.product(*axes))
    members = []
    for row in rows:
        point = dict(zip(names, (float(v) for v in row), strict=True))
        num, den, dead_time = parsed.evaluate(point)
        label = ", ".join(f"{k}={v:g}" for k, v in point.items())
        extra = 0.0 if delay is None else float(delay)
        members.append(as_plant((num, den), delay=float(dead_time) + extra, name=label))
    return members


class RobustBatch(Sequence[RobustResult]):
    """The results of :func:`tune_robust_batch`, in order (families x specs, family-major)."""

    def __init__(self, results: Sequence[RobustResult]):
        self._results = list(results)

    def __len__(self) -> int:
        return len(self._results)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return RobustBatch(self._results[index])
        return self._results[index]

    def __repr__(self) -> str:
        lines = [f"RobustBatch({len(self)} robust designs)"]
        lines += [f"  [{i}] {r!r}" for i, r in enumerate(self._results[:5])]
        if len(self) > 5:
            lines.append(f"  ... ({len(self) - 5} more)")
        return "\n".join(lines)

    def records(self) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self._results]


def _weights(weights: Any, count: int, aggregate: str) -> tuple[float, ...]:
    if weights is None:
        return tuple([1.0 / count] * count)
    if aggregate == "max":
        raise ValueError("weights: only with aggregate='mean' (the max has no weights)")
    try:
        values = np.asarray(weights, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError("weights: give one positive number per member") from None
    if values.size != count:
        raise ValueError(f"weights: give one per member ({count}), got {values.size}")
    if not np.all(np.isfinite(values)) or np.any(values <= 0.0):
        raise ValueError("weights: every weight must be a positive finite number")
    return tuple((values / values.sum()).tolist())


def _members(plants: Any) -> list[PlantLike]:
    if isinstance(plants, str) or not isinstance(plants, Sequence):
        raise ValueError(
            "plants: give a list of member plants (or plant_family(...)); for one plant, "
            "tune is the call"
        )
    members = list(plants)
    if not members:
        raise ValueError("plants: the family is empty; give two or more member plants")
    if len(members) == 1:
        raise ValueError("plants: a family of one member is a plain case; tune is the call")
    return members


def tune_robust_batch(
    families: Sequence[Sequence[PlantLike]],
    ts: Any,
    po: Any,
    structure: str = "PID",
    *,
    aggregate: str = "max",
    weights: Any = None,
    progress: bool = False,
    on_chunk: OnChunk | None = None,
    workers: int = 1,
    executor: Executor | None = None,
    threads: int | None = None,
    objective: Callable[..., Any] | None = None,
    **kwargs: Any,
) -> RobustBatch:
    """Robust designs for every family against every spec, in one batched call.

    ``ts`` and ``po`` broadcast against each other (a meshgrid for a design grid); the problems
    are families x specs, family-major. Every other argument as :func:`tune_robust`; case
    options apply to every member.
    """
    if not isinstance(aggregate, str) or aggregate.lower() not in AGGREGATES:
        raise ValueError(f"aggregate={aggregate!r}: choose one of {', '.join(AGGREGATES)}")
    aggregate = aggregate.lower()
    if objective is not None:
        kwargs["objective"] = objective
    case_options = {k: kwargs.pop(k) for k in list(kwargs) if k in CASE_OPTIONS}
    for key in ("delay", "name", "target"):
        if key in case_options:
            raise ValueError(f"{key}: give it per member plant (e.g. exp(-L*s) or as_plant)")
    options = split_options(kwargs)
    try:
        ts_arr, po_arr = np.broadcast_arrays(
            np.asarray(ts, dtype=float), np.asarray(po, dtype=float)
        )
    except (TypeError, ValueError):
        raise ValueError("ts, po: give numbers whose shapes broadcast (or a scalar)") from None
    specs = list(zip(ts_arr.ravel().tolist(), po_arr.ravel().tolist(), strict=True))
    if not isinstance(families, Sequence) or isinstance(families, str) or not families:
        raise ValueError("families: give a list of families (each a list of member plants)")
    problems = []
    for family in families:
        members = [as_plant(p) for p in _members(family)]
        member_weights = _weights(weights, len(members), aggregate)
        for t, o in specs:
            cases = tuple(make_case(p, t, o, structure, **case_options) for p in members)
            problems.append(Problem(cases, aggregate, member_weights))
    results = tune_problems(
        problems,
        options,
        progress=progress,
        on_chunk=on_chunk,
        workers=workers,
        executor=executor,
        threads=threads,
    )
    return RobustBatch(results)


def tune_robust(
    plants: Sequence[PlantLike],
    ts: Any,
    po: Any,
    structure: str = "PID",
    *,
    aggregate: str = "max",
    weights: Any = None,
    **kwargs: Any,
) -> RobustResult | RobustBatch:
    """One PI/PID/PIDF for every member plant of a family (robust, multi-model tuning).

    Minimises the worst (``aggregate="max"``) or the weighted mean (``"mean"``, ``weights``:
    one positive number per member, normalised) of the members' objectives (each member's
    objective as in :func:`sostiae_jax.tune`, with the same spec and options), keeping the best
    point at which every member's closed loop is stable.

    Args:
      plants: two or more member plants (anything :func:`sostiae_jax.tune` takes), e.g. from
        :func:`plant_family`.
      ts, po: the spec; arrays broadcast against each other for a design grid (then a
        :class:`RobustBatch` of one design per spec is returned).
      structure, **kwargs: as :func:`sostiae_jax.tune` (case options for every member, search
        options, ``workers``, ``executor``, ``threads``, ``progress``).

    Returns:
      A :class:`~sostiae_jax.result.RobustResult` (``kp, ki, kd, tf, objective, stable,
      status, members``, the worst member's ``settling_time``, ``overshoot``, ``ms``), or a
      :class:`RobustBatch` for several specs.

    >>> family = plant_family("k/(s+1)^3", k=(0.7, 1.4), points=2)
    >>> r = tune_robust(family, ts=8.0, po=5.0, structure="PI", starts=8)
    >>> r.stable, len(r.members), r.aggregate
    (True, 2, 'max')
    """
    batch = tune_robust_batch(
        [plants], ts, po, structure, aggregate=aggregate, weights=weights, **kwargs
    )
    if np.size(ts) == 1 and np.size(po) == 1:
        return batch[0]
    return batch
