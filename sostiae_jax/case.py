"""Validated inputs: one tuning problem (:class:`Case`), the search settings (:class:`TuneOptions`)
and the gain normalisation (:func:`gain_scale`).

This is the door of the user layer: every argument is checked here, once, in plain Python, and
every mistake is a one-line ``ValueError`` that names the argument and the fix (a misspelt
option too: :func:`split_options`). Nothing below this layer validates again.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .controller import validate_structure
from .grid import reporting_grid
from .plant import Plant, PlantLike, as_plant
from .target import resample_target

__all__ = [
    "CRITERIA",
    "METHODS",
    "Case",
    "TuneOptions",
    "make_case",
    "gain_scale",
    "split_options",
    "CASE_OPTIONS",
]

CRITERIA = ("iae", "ise", "itae")
METHODS = ("gauss-newton", "optax")
#: A sampled controller must sample at least this many times per settling time.
MIN_SAMPLES_PER_TS = 5


@dataclass(frozen=True)
class TuneOptions:
    """Search settings shared by every case of a call (all have sensible defaults).

    Per case: the objective at ``starts`` points on the search grid (the paper's zero start
    plus ``starts - 1`` drawn log-uniformly in [0.02, 50], normalised gains, from ``seed``); a
    local search from the zero start and the ``refine - 1`` best other points on the search
    grid; the candidates ranked on the reporting grid and the best stable one polished there
    until it converges (at most ``polish_iterations``). Defaults were chosen with
    ``benchmarks/throughput.py`` (quality and speed).

    Attributes:
      starts: points screened per case (the first is the zero start).
      refine: screened points refined per case, the zero start always among them.
      iterations: most Gauss-Newton iterations on the search grid (converged cases stop early).
      search_steps: steps of the search grid over the horizon (finer where the plant needs it,
        see :mod:`sostiae_jax.grid`).
      polish_iterations: most Gauss-Newton iterations on the reporting grid (0 disables).
      hops: rounds of basin hopping for problems with narrow or run-away basins (plants with
        right-half-plane dynamics or a lightly damped pair, 2-DOF controllers; 0 disables; see
        :mod:`sostiae_jax.search`).
      seed: seed of the random starts; the same seed gives the same results.
      chunk_size: cases per compiled batch (bounds memory).
      method: ``"gauss-newton"`` (default, for the built-in criteria) or ``"optax"``
        (projected gradient steps; the only method for a custom ``objective``).
      optimizer: an ``optax.GradientTransformation`` for ``method="optax"`` (default: see
        :mod:`sostiae_jax.gradient_search`).
      steps: optax steps per start (``method="optax"``).
      objective: a custom objective ``fn(t, y, u, y_target) -> scalar`` in JAX (see
        :func:`sostiae_jax.tune`); implies ``method="optax"``.
    """

    starts: int = 64
    refine: int = 3
    iterations: int = 30
    search_steps: int = 250
    polish_iterations: int = 60
    hops: int = 3
    seed: int = 0
    chunk_size: int = 512
    method: str = "gauss-newton"
    optimizer: Any = None
    steps: int = 200
    objective: Callable[..., Any] | None = None

    def __post_init__(self) -> None:
        for name in ("starts", "refine", "iterations", "search_steps", "chunk_size", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name}={value!r}: must be a positive integer")
        for name in ("polish_iterations", "hops"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ValueError(f"{name}={value!r}: must be an integer >= 0")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed={self.seed!r}: must be an integer")
        if not isinstance(self.method, str) or self.method.lower() not in METHODS:
            raise ValueError(f"method={self.method!r}: choose one of {', '.join(METHODS)}")
        object.__setattr__(self, "method", self.method.lower())
        if self.objective is not None:
            if not callable(self.objective):
                raise ValueError(
                    f"objective={self.objective!r}: pass a function fn(t, y, u, y_target) "
                    "returning a scalar"
                )
            from .gradient_search import validate_objective

            validate_objective(self.objective)  # traceable, one real scalar (jax.eval_shape)
            object.__setattr__(self, "method", "optax")
        if self.optimizer is not None:
            if not _is_gradient_transformation(self.optimizer):
                raise ValueError(
                    f"optimizer: {type(self.optimizer).__name__} is not an "
                    "optax.GradientTransformation; pass e.g. optax.adam(0.05)"
                )
            if self.method != "optax":
                raise ValueError("optimizer: only used with method='optax' (or an objective)")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _is_gradient_transformation(value: Any) -> bool:
    return callable(getattr(value, "init", None)) and callable(getattr(value, "update", None))


@dataclass(frozen=True)
class Case:
    """One validated tuning problem: a plant, a controller structure, a target and what to ask.

    ``target`` is ``None`` for the eq. (3) second-order target from ``ts`` and ``po``, or a
    ``(t, y)`` pair of arrays (the paper's time-series path; the horizon is then ``t[-1]``).
    ``criterion`` is ``"iae"`` (eq. 4), ``"ise"`` or ``"itae"`` of ``e = target - y``;
    ``load_weight`` adds that multiple of the IAE after a unit load step at the plant input;
    ``setpoint_weight`` (b) and ``derivative_weight`` (c) make the controller 2-DOF;
    ``ms_max``, ``mt_max``, ``u_max``, ``noise_max`` are limits on the maximum sensitivity, the
    maximum complementary sensitivity, the peak control signal after the unit step and the
    controller's high-frequency gain (PIDF); ``sample_time`` makes the controller sampled.
    """

    plant: Plant
    structure: str
    tf: float
    ts: float
    po: float
    target: tuple[np.ndarray, np.ndarray] | None = None
    lower: tuple[float, float, float] | None = None
    upper: tuple[float, float, float] | None = None
    name: str = ""
    ms_max: float | None = None
    criterion: str = "iae"
    load_weight: float = 0.0
    setpoint_weight: float = 1.0
    derivative_weight: float = 1.0
    mt_max: float | None = None
    u_max: float | None = None
    noise_max: float | None = None
    sample_time: float | None = None

    @property
    def horizon(self) -> float:
        """Simulation horizon in seconds: ``5 Ts`` (section 3.2), or the target's last time."""
        if self.target is not None:
            return float(self.target[0][-1])
        return 5.0 * self.ts


#: The keyword arguments of :func:`make_case` that a front door passes through.
CASE_OPTIONS = (
    "tf",
    "delay",
    "target",
    "lower",
    "upper",
    "name",
    "ms_max",
    "criterion",
    "load_weight",
    "setpoint_weight",
    "derivative_weight",
    "mt_max",
    "u_max",
    "noise_max",
    "sample_time",
)


def split_options(options: Mapping[str, Any], where: str = "option") -> TuneOptions:
    """Build :class:`TuneOptions` from keyword arguments, refusing unknown names in one line.

    >>> split_options({"starts": 8}).starts
    8
    >>> split_options({"chunksize": 4})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: chunksize: unknown option (did you mean chunk_size?); valid options: starts, ...
    """
    valid = TuneOptions.names()
    for key in options:
        if key not in valid:
            close = difflib.get_close_matches(key, valid + CASE_OPTIONS, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"{key}: unknown {where}{hint}; valid options: {', '.join(valid)}")
    return TuneOptions(**options)


def _bounds(value: Any, name: str) -> tuple[float, float, float] | None:
    if value is None:
        return None
    try:
        array = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{name}: give three numbers (Kp, Ki, Kd)") from None
    if array.size != 3 or not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: give three finite numbers (Kp, Ki, Kd), e.g. {name}=(0, 0, 0)")
    return (float(array[0]), float(array[1]), float(array[2]))


def _number(value: Any, name: str, hint: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r}: {hint}") from None
    if not math.isfinite(number):
        raise ValueError(f"{name}={value!r}: {hint}")
    return number


def _positive(value: Any, name: str) -> float:
    number = _number(value, name, "must be a positive number of seconds")
    if number <= 0.0:
        raise ValueError(f"{name}={value!r}: must be a positive number of seconds")
    return number


def _percent(value: Any) -> float:
    number = _number(value, "po", "percent overshoot must be a number in [0, 100), e.g. po=5")
    if number < 0.0 or number >= 100.0:
        raise ValueError(f"po={value!r}: percent overshoot must lie in [0, 100), e.g. po=5")
    return number


def _limit(value: Any, name: str, above: float, example: str) -> float | None:
    if value is None:
        return None
    number = _number(value, name, f"give a number > {above:g}, e.g. {name}={example}")
    if number <= above:
        raise ValueError(f"{name}={value!r}: give a limit > {above:g}, e.g. {name}={example}")
    return number


def _weight(value: Any, name: str) -> float:
    number = _number(value, name, "a weight in [0, 1], e.g. 0.5")
    if not 0.0 <= number <= 1.0:
        raise ValueError(f"{name}={value!r}: the weight must lie in [0, 1] (1 is the 1-DOF PID)")
    return number


def _target(target: Any, ts: Any, po: Any):
    try:
        t_target, y_target = target
    except (TypeError, ValueError):
        raise ValueError("target: pass a (t, y) pair of arrays") from None
    try:
        t_arr = np.asarray(t_target, dtype=np.float64).ravel()
        y_arr = np.asarray(y_target, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError("target: the (t, y) arrays must hold numbers") from None
    resample_target(t_arr, y_arr, t_arr[-1:] if t_arr.size else t_arr)  # validates
    if t_arr[0] > 0.0 or t_arr[-1] <= 0.0:
        raise ValueError("target: time samples must start at t <= 0 and end after t = 0")
    ts_value = float(t_arr[-1]) / 5.0 if ts is None else _positive(ts, "ts")
    po_value = 0.0 if po is None else _percent(po)
    return (t_arr, y_arr), ts_value, po_value


def make_case(
    plant: PlantLike,
    ts: float | None = None,
    po: float | None = None,
    structure: str = "PID",
    *,
    tf: float | None = None,
    delay: float | None = None,
    target: tuple[Any, Any] | None = None,
    lower: Any = None,
    upper: Any = None,
    name: str = "",
    ms_max: float | None = None,
    criterion: str = "iae",
    load_weight: float = 0.0,
    setpoint_weight: float = 1.0,
    derivative_weight: float = 1.0,
    mt_max: float | None = None,
    u_max: float | None = None,
    noise_max: float | None = None,
    sample_time: float | None = None,
) -> Case:
    """Validate one case (see :func:`sostiae_jax.tune` for the arguments).

    Raises a one-line ``ValueError`` naming the argument and the fix.
    """
    if not isinstance(criterion, str) or criterion.lower() not in CRITERIA:
        raise ValueError(f"criterion={criterion!r}: choose one of {', '.join(CRITERIA)}")
    criterion = criterion.lower()
    load = _number(load_weight, "load_weight", "give a weight >= 0, e.g. load_weight=1")
    if load < 0.0:
        raise ValueError(f"load_weight={load_weight!r}: give a weight >= 0, e.g. load_weight=1")
    b = _weight(setpoint_weight, "setpoint_weight")
    c = _weight(derivative_weight, "derivative_weight")
    ms_limit = _limit(ms_max, "ms_max", 1.0, "1.6")
    mt_limit = _limit(mt_max, "mt_max", 1.0, "1.3")
    u_limit = _limit(u_max, "u_max", 0.0, "5")
    noise_limit = _limit(noise_max, "noise_max", 0.0, "20")
    sample = None if sample_time is None else _positive(sample_time, "sample_time")
    plant_obj = as_plant(plant, delay=delay, name=name)
    structure, tf_value = validate_structure(structure, plant_obj, tf, sample)
    if target is not None:
        target_arrays, ts_value, po_value = _target(target, ts, po)
    else:
        if ts is None or po is None:
            raise ValueError("ts, po: give a settling time and an overshoot, or a target=(t, y)")
        target_arrays, ts_value, po_value = None, _positive(ts, "ts"), _percent(po)
    if noise_limit is not None and structure != "PIDF":
        raise ValueError(
            "noise_max: limits the high-frequency gain Kp + Kd/Tf of a PIDF; use "
            "structure='PIDF' with tf"
        )
    if u_limit is not None and structure == "PID" and c != 0.0 and sample is None:
        raise ValueError(
            "u_max: the ideal derivative kicks u with an impulse at the step; use "
            "derivative_weight=0, structure='PIDF' or a sample_time"
        )
    if sample is not None:
        if sample > ts_value / MIN_SAMPLES_PER_TS:
            raise ValueError(
                f"sample_time={sample_time!r}: must be well below ts={ts_value:g} (at most "
                f"ts/{MIN_SAMPLES_PER_TS} = {ts_value / MIN_SAMPLES_PER_TS:g} s; 20 samples "
                "per settling time or more is usual)"
            )
        periods = plant_obj.delay / sample
        if plant_obj.delay > 0.0 and abs(periods - round(periods)) > 1e-6 * max(1.0, periods):
            raise ValueError(
                f"delay: the dead time {plant_obj.delay:g} s must be a whole number of samples "
                f"of sample_time={sample:g} s with a sampled controller"
            )
    lower_b = _bounds(lower, "lower")
    upper_b = _bounds(upper, "upper")
    if (
        lower_b is not None
        and upper_b is not None
        and any(lo > up for lo, up in zip(lower_b, upper_b, strict=True))
    ):
        raise ValueError("lower, upper: every lower bound must be <= its upper bound")
    case = Case(
        plant=plant_obj,
        structure=structure,
        tf=tf_value,
        ts=ts_value,
        po=po_value,
        target=target_arrays,
        lower=lower_b,
        upper=upper_b,
        name=name or plant_obj.name,
        ms_max=ms_limit,
        criterion=criterion,
        load_weight=load,
        setpoint_weight=b,
        derivative_weight=c,
        mt_max=mt_limit,
        u_max=u_limit,
        noise_max=noise_limit,
        sample_time=sample,
    )
    reporting_grid(case.horizon, plant_obj.delay, sample)  # a grid too long is an input error
    return case


def gain_scale(plant: Plant, ts: float) -> np.ndarray:
    """Scales ``(kappa, kappa/tau, kappa tau)`` from normalised to absolute gains.

    ``tau = ts`` and ``kappa = 1/|G(j/tau)|`` (exact dead time). These follow the paper's scaling
    symmetries (time scaling by ``a``: Ki / a, Kd * a; gain scaling by K: all gains / K), so that
    optimal normalised gains are of order one for every plant.
    """
    magnitude = float(abs(plant.frequency_response(np.array([1.0 / ts]))[0]))
    kappa = 1.0 / magnitude if math.isfinite(magnitude) and magnitude > 1e-300 else 1.0
    if not math.isfinite(kappa) or kappa <= 0.0:
        kappa = 1.0
    return np.array([kappa, kappa / ts, kappa * ts])
