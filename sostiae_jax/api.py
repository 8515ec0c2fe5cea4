"""The front door: :func:`tune` for one case, :func:`tune_batch` and :func:`tune_cases` for many.

This is the user layer. It validates every argument once, in plain Python, converts plants and
specs to arrays, runs the jitted core (:mod:`sostiae_jax.optimize`) on padded, fixed-shape
batches, checks stability on the host and builds :class:`~sostiae_jax.result.TuneResult` objects.

Pipeline per batch: search on a coarse grid from every start -> per case, the best candidate
whose closed loop is stable -> polish on the reporting grid -> figures on the reporting grid.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import jax
import jax.numpy as jnp
import numpy as np

from . import plant as plant_module
from .grid import Grid, reporting_grid, search_grid
from .optimize import (
    INNER_ITERATIONS,
    MODEL_DTYPE,
    MODEL_SAMPLES,
    POLISH_INNER,
    POLISH_SAMPLES,
    CaseArrays,
    SensitivityArrays,
    gauss_newton_step,
    model_stride,
    objective_and_jacobian,
    objective_batch,
    projected_gauss_newton,
    simulate_batch,
)
from .plant import Plant, PlantLike, as_plant
from .result import BatchResult, Status, TuneResult
from .robustness import ControlEffort, control_effort, margins, nyquist_stable
from .simulate import LoopArrays, closed_loop_rows
from .structures import derivative_mode, validate_structure
from .target import resample_target, target_response

__all__ = [
    "Case",
    "TuneOptions",
    "evaluate",
    "evaluate_cases",
    "gain_scale",
    "make_case",
    "tune",
    "tune_batch",
    "tune_cases",
]

#: Default cap on the normalised gains (see :func:`gain_scale`): Kp <= 100 kappa,
#: Ki <= 100 kappa/Ts, Kd <= 100 kappa Ts.
DEFAULT_UPPER_THETA = 100.0
#: Order of the Pade stand-in of a dead time, used for the pole check only (the response itself is
#: simulated with the exact delay).
PADE_ORDER = 8
#: Frequencies (log-spaced over 1e-2/Ts .. 1e2/Ts) and weight of the Ms penalty (see
#: :class:`~sostiae_jax.optimize.SensitivityArrays`); the penalty is per second of horizon.
MS_POINTS = 300
MS_PENALTY = 1e4
#: A result whose Ms exceeds ``ms_max`` by more than this fraction gets ``MS_LIMIT_EXCEEDED``.
MS_TOLERANCE = 0.01


@dataclass(frozen=True)
class TuneOptions:
    """Search settings shared by every case of a call (all have sensible defaults).

    Per case: the objective at ``starts`` points on the coarse search grid (the paper's zero
    start plus ``starts - 1`` drawn log-uniformly in [0.05, 5], normalised gains, from ``seed``);
    projected Gauss-Newton for the L1 objective from the zero start and the ``refine - 1`` best
    other points, on the search grid; the best stable result; the same method again on the
    reporting grid. Defaults were chosen with ``benchmarks/throughput.py`` (quality and speed).

    Attributes:
      starts: points screened per case (the first is the zero start).
      refine: screened points refined per case, the zero start always among them (at most
        ``starts``).
      iterations: most Gauss-Newton iterations on the search grid (one batched evaluation of
        the objective and its Jacobian each; converged cases stop early).
      search_steps: steps of the coarse search grid over the horizon.
      polish_iterations: most Gauss-Newton iterations on the reporting grid from the selected
        point (0 disables).
      seed: seed of the random starts; the same seed gives the same results.
      chunk_size: cases per compiled batch (bounds memory).
    """

    starts: int = 32
    refine: int = 3
    iterations: int = 30
    search_steps: int = 250
    polish_iterations: int = 20
    seed: int = 0
    chunk_size: int = 256

    def __post_init__(self) -> None:
        for name in ("starts", "refine", "iterations", "search_steps", "chunk_size"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"{name}={value!r}: must be a positive integer")
        if not isinstance(self.polish_iterations, int | np.integer) or self.polish_iterations < 0:
            raise ValueError(f"polish_iterations={self.polish_iterations!r}: must be an int >= 0")
        if not isinstance(self.seed, int | np.integer):
            raise ValueError(f"seed={self.seed!r}: must be an integer")


@dataclass(frozen=True)
class Case:
    """One validated tuning problem: a plant, a structure and a target.

    ``target`` is ``None`` for the eq. (3) second-order target from ``ts`` and ``po``, or a
    ``(t, y)`` pair of arrays (the paper's time-series path; the horizon is then ``t[-1]``).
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

    @property
    def horizon(self) -> float:
        """Simulation horizon in seconds: ``5 Ts`` (section 3.2), or the target's last time."""
        if self.target is not None:
            return float(self.target[0][-1])
        return 5.0 * self.ts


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
) -> Case:
    """Validate one case (see :func:`tune` for the arguments); raises a one-line ``ValueError``."""
    if ms_max is not None:
        try:
            ms_max = float(ms_max)
        except (TypeError, ValueError):
            raise ValueError(f"ms_max={ms_max!r}: give a number > 1, e.g. ms_max=1.6") from None
        if not math.isfinite(ms_max) or ms_max <= 1.0:
            raise ValueError(f"ms_max={ms_max!r}: Ms is always >= 1; give a limit > 1, e.g. 1.6")
    plant_obj = as_plant(plant, delay=delay, name=name)
    structure, tf_value = validate_structure(structure, plant_obj, tf)
    target_arrays = None
    if target is not None:
        try:
            t_target, y_target = target
        except (TypeError, ValueError):
            raise ValueError("target: pass a (t, y) pair of arrays") from None
        t_arr = np.asarray(t_target, dtype=np.float64).ravel()
        y_arr = np.asarray(y_target, dtype=np.float64).ravel()
        resample_target(t_arr, y_arr, t_arr[-1:] if t_arr.size else t_arr)  # validates
        if t_arr[0] > 0.0 or t_arr[-1] <= 0.0:
            raise ValueError("target: time samples must start at t <= 0 and end after t = 0")
        target_arrays = (t_arr, y_arr)
        ts_value = float(t_arr[-1]) / 5.0 if ts is None else _positive(ts, "ts")
        po_value = 0.0 if po is None else float(po)
    else:
        if ts is None or po is None:
            raise ValueError("ts, po: give a settling time and an overshoot, or a target=(t, y)")
        ts_value = _positive(ts, "ts")
        po_value = _percent(po)
    lower_b = _bounds(lower, "lower")
    upper_b = _bounds(upper, "upper")
    if (
        lower_b is not None
        and upper_b is not None
        and any(lo > up for lo, up in zip(lower_b, upper_b, strict=True))
    ):
        raise ValueError("lower, upper: every lower bound must be <= its upper bound")
    return Case(
        plant_obj,
        structure,
        tf_value,
        ts_value,
        po_value,
        target_arrays,
        lower_b,
        upper_b,
        name or plant_obj.name,
        ms_max,
    )


def _positive(value: Any, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}={value!r}: must be a positive number of seconds") from None
    if not math.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name}={value!r}: must be a positive number of seconds")
    return number


def _percent(value: Any) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"po={value!r}: percent overshoot must be a number in [0, 100)") from None
    if not math.isfinite(number) or number < 0.0 or number >= 100.0:
        raise ValueError(f"po={value!r}: percent overshoot must lie in [0, 100), e.g. po=5")
    return number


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


@dataclass
class _Prepared:
    case: Case
    scale: np.ndarray
    lower: np.ndarray  # theta units
    upper: np.ndarray
    search: Grid
    report: Grid
    stand_in: tuple[np.ndarray, np.ndarray, np.ndarray, float] = field(repr=False)


def _pade_stand_in(plant: Plant) -> plant_module.Realisation:
    if plant.delay == 0.0:
        return plant.a, plant.b, plant.c, plant.d
    num, den = control.pade(plant.delay, PADE_ORDER)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ad, bd, cd, dd = plant_module._realise(np.asarray(num), np.asarray(den))
    n, k = plant.order, ad.shape[0]
    a = np.zeros((n + k, n + k))
    a[:n, :n] = plant.a
    a[:n, n:] = np.outer(plant.b, cd)
    a[n:, n:] = ad
    b = np.concatenate([plant.b * dd, bd])
    c = np.concatenate([plant.c, plant.d * cd])
    return a, b, c, float(plant.d * dd)


def _prepare(case: Case, options: TuneOptions) -> _Prepared:
    scale = gain_scale(case.plant, case.ts)
    lower = np.zeros(3) if case.lower is None else np.asarray(case.lower) / scale
    upper = (
        np.full(3, DEFAULT_UPPER_THETA) if case.upper is None else np.asarray(case.upper) / scale
    )
    if case.structure == "PI":
        lower[2] = upper[2] = 0.0
    if np.any(lower > upper):
        raise ValueError("lower, upper: every lower bound must be <= its upper bound")
    report = reporting_grid(case.horizon, case.plant.delay)
    searching = search_grid(case.horizon, options.search_steps, case.plant.delay)
    return _Prepared(case, scale, lower, upper, searching, report, _pade_stand_in(case.plant))


def _bucket(value: int, step: int) -> int:
    return max(step, int(math.ceil(value / step)) * step)


def _pow2(value: int) -> int:
    return 1 << max(0, int(math.ceil(math.log2(max(1, value)))))


def _pad_matrix(a: np.ndarray, b: np.ndarray, c: np.ndarray, n: int):
    k = a.shape[0]
    a_pad = -np.eye(n)
    a_pad[:k, :k] = a
    b_pad = np.zeros(n)
    b_pad[:k] = b
    c_pad = np.zeros(n)
    c_pad[:k] = c
    return a_pad, b_pad, c_pad


def _loop_arrays(
    items: Sequence[_Prepared], grid_of: Callable[[_Prepared], Grid], n: int, stand_in: bool = False
) -> LoopArrays:
    rows = []
    for item in items:
        if stand_in:
            a, b, c, d = item.stand_in
        else:
            a, b, c, d = item.case.plant.a, item.case.plant.b, item.case.plant.c, item.case.plant.d
        rows.append(_pad_matrix(a, b, c, n) + (d,))
    mode = np.array([derivative_mode(item.case.structure) for item in items])
    grids = [grid_of(item) for item in items]
    return LoopArrays(
        a=jnp.asarray(np.stack([r[0] for r in rows])),
        b=jnp.asarray(np.stack([r[1] for r in rows])),
        c=jnp.asarray(np.stack([r[2] for r in rows])),
        d=jnp.asarray(np.array([r[3] for r in rows], dtype=np.float64)),
        ideal=jnp.asarray((mode == 1).astype(np.float64)),
        filtered=jnp.asarray((mode == 2).astype(np.float64)),
        tf=jnp.asarray(np.array([item.case.tf if item.case.tf > 0 else 1.0 for item in items])),
        h=jnp.asarray(np.array([g.dt for g in grids])),
        delay_steps=jnp.asarray(
            np.array([0 if stand_in else g.delay_steps for g in grids], dtype=np.int32)
        ),
    )


def _target_on(case: Case, grid: Grid, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(grid.n_steps + 1) * grid.dt
    if case.target is None:
        y = target_response(t, case.ts, case.po)
    else:
        y = resample_target(case.target[0], case.target[1], t)
    padded = np.zeros(n_steps + 1)
    padded[: grid.n_steps + 1] = y
    weights = np.zeros(n_steps + 1)  # trapezoid weights, zero past the case's horizon
    weights[: grid.n_steps + 1] = grid.dt
    weights[0] = weights[grid.n_steps] = 0.5 * grid.dt
    return padded, weights


def _case_arrays(items, grid_of, n_plant, n_steps) -> CaseArrays:
    loop = _loop_arrays(items, grid_of, n_plant)
    targets, weights = zip(
        *[_target_on(item.case, grid_of(item), n_steps) for item in items], strict=True
    )
    scale = np.stack([item.scale for item in items])
    omega = np.stack([np.logspace(-2.0, 2.0, MS_POINTS) / item.case.ts for item in items])
    sensitivity = SensitivityArrays(
        omega=jnp.asarray(omega),
        plant=jnp.asarray(
            np.stack(
                [i.case.plant.frequency_response(w) for i, w in zip(items, omega, strict=True)]
            )
        ),
        ms_max=jnp.asarray(np.array([item.case.ms_max or 0.0 for item in items])),
        weight=jnp.asarray(np.array([MS_PENALTY * item.case.horizon for item in items])),
    )
    return CaseArrays(
        loop,
        jnp.asarray(np.stack(targets)),
        jnp.asarray(np.stack(weights)),
        jnp.asarray(scale),
        sensitivity,
    )


@jax.jit
def _closed_loop_matrices(loop: LoopArrays, gains: jax.Array) -> jax.Array:
    """Closed-loop A matrices for gains ``(B, K, 3)`` -> ``(B, K, n+2, n+2)``."""

    def one(single_loop, g):
        m, x0, _ = closed_loop_rows(single_loop, g)
        ns = x0.shape[0]
        a = m[:ns, :ns]
        # With Ki = 0 the integrator state feeds nothing: its eigenvalue 0 is not a pole of the
        # loop (python-control's minreal cancels it), so give it a harmless -1 instead.
        xi = ns - 2
        decoupled = a.at[xi].set(-jnp.eye(ns)[xi])
        return jnp.where(g[1] == 0.0, decoupled, a)

    return jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, 0))(loop, gains)


def _start_points(options: TuneOptions) -> np.ndarray:
    rng = np.random.default_rng(options.seed)
    starts = np.exp(rng.uniform(np.log(0.05), np.log(5.0), size=(options.starts, 3)))
    starts[0] = 0.0
    return starts


def _max_real(matrices: np.ndarray) -> np.ndarray:
    eig = np.linalg.eigvals(matrices)
    return np.max(eig.real, axis=-1)


@dataclass
class _Chunk:
    """One padded, fixed-shape batch and its arrays on the search and reporting grids."""

    items: list[_Prepared]
    size: int
    n_stand_in: int
    n_search: int
    n_report: int
    ring: int
    ring_search: int
    use_ms: bool
    search_cases: CaseArrays
    report_cases: CaseArrays
    stand_in: LoopArrays
    lower: jax.Array
    upper: jax.Array
    scale: np.ndarray


def _make_chunk(items: list[_Prepared], chunk_size: int) -> _Chunk:
    """Pad ``items`` to a fixed-shape batch (a power of two up to ``chunk_size``)."""
    size = max(min(_pow2(len(items)), _pow2(chunk_size)), len(items))
    padded = items + [items[0]] * (size - len(items))
    use_delay = items[0].case.plant.delay > 0.0
    n_plant = _bucket(max(item.case.plant.order for item in padded), 4)
    n_stand_in = _bucket(max(item.stand_in[0].shape[0] for item in padded), 4)
    n_search = _bucket(max(item.search.n_steps for item in padded), 64)
    n_report = _bucket(max(item.report.n_steps for item in padded), 256)
    ring = _pow2(max(item.report.delay_steps for item in padded) + 2) if use_delay else 0
    ring_search = _pow2(max(item.search.delay_steps for item in padded) + 2) if use_delay else 0
    search_cases = _case_arrays(padded, lambda item: item.search, n_plant, n_search)
    report_cases = _case_arrays(padded, lambda item: item.report, n_plant, n_report)
    return _Chunk(
        items=items,
        size=size,
        n_stand_in=n_stand_in,
        n_search=n_search,
        n_report=n_report,
        ring=ring,
        ring_search=ring_search,
        use_ms=any(item.case.ms_max is not None for item in padded),
        search_cases=search_cases,
        report_cases=report_cases,
        stand_in=_loop_arrays(padded, lambda item: item.report, n_stand_in, stand_in=True),
        lower=jnp.asarray(np.stack([item.lower for item in padded])[:, None, :]),
        upper=jnp.asarray(np.stack([item.upper for item in padded])[:, None, :]),
        scale=np.stack([item.scale for item in padded]),
    )


def _max_real_of(chunk: _Chunk, theta: np.ndarray) -> np.ndarray:
    """Largest closed-loop pole real part for theta ``(B, K, 3)`` -> ``(B, K)``."""
    gains = jnp.asarray(theta * chunk.scale[:, None, :])
    return _max_real(np.asarray(_closed_loop_matrices(chunk.stand_in, gains)))


def _select_stable(
    chunk: _Chunk, candidates: np.ndarray, losses: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per case, the candidate ``(B, K, 3)`` of least loss among the stable ones.

    Returns ``(theta (B, 3), any_stable (B,))``; a case with no stable candidate gets its least
    loss candidate (reported as ``no_stable_solution`` later).
    """
    stable = _max_real_of(chunk, candidates) < 0.0
    finite = np.where(np.isfinite(losses), losses, np.inf)
    ranked = np.where(stable, finite, np.inf)
    any_stable = np.isfinite(ranked).any(axis=1)
    pick = np.where(any_stable, ranked.argmin(axis=1), finite.argmin(axis=1))
    return candidates[np.arange(chunk.size), pick], np.asarray(any_stable)


def _refine_on(
    chunk: _Chunk, report: bool, theta: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray]:
    """Projected Gauss-Newton from theta ``(G, B, 3)`` on the search or the reporting grid.

    Returns ``(theta (G, B, 3), f (G, B))``.
    """
    cases = chunk.report_cases if report else chunk.search_cases
    n_steps = chunk.n_report if report else chunk.n_search
    ring = chunk.ring if report else chunk.ring_search
    groups, size = theta.shape[:2]
    lower, upper = np.asarray(chunk.lower)[:, 0], np.asarray(chunk.upper)[:, 0]
    lower_k = np.broadcast_to(lower[None], theta.shape).reshape(-1, 3)
    upper_k = np.broadcast_to(upper[None], theta.shape).reshape(-1, 3)
    samples = POLISH_SAMPLES if report else MODEL_SAMPLES
    inner = POLISH_INNER if report else INNER_ITERATIONS
    stride = model_stride(n_steps, samples)
    weights = np.tile(np.asarray(cases.weights).T[::stride] * stride, (1, groups))  # (n, G B)
    weights = weights.astype(MODEL_DTYPE)

    def evaluate(points: np.ndarray):
        lin = objective_and_jacobian(
            cases,
            jnp.asarray(points.reshape(groups, size, 3)),
            n_steps,
            ring,
            chunk.use_ms,
            samples,
        )
        step = gauss_newton_step(lin, weights, points, lower_k, upper_k, inner)
        return np.asarray(lin.f).reshape(-1), step

    flat, f, _ = projected_gauss_newton(
        evaluate, theta.reshape(-1, 3), lower_k, upper_k, iterations
    )
    return flat.reshape(theta.shape), f.reshape(groups, size)


def _search_chunk(chunk: _Chunk, options: TuneOptions) -> np.ndarray:
    """Screen the starts, refine the best, select the best stable, polish; theta ``(B, 3)``."""
    size = chunk.size
    starts = _start_points(options)
    count = starts.shape[0]
    lower, upper = np.asarray(chunk.lower)[:, 0], np.asarray(chunk.upper)[:, 0]
    screened = np.clip(starts[:, None, :], lower[None], upper[None])  # (S, B, 3)
    screen_loss = np.asarray(
        objective_batch(
            chunk.search_cases,
            jnp.asarray(screened),
            chunk.n_search,
            chunk.ring_search,
            chunk.use_ms,
        )
    )  # (S, B)
    refine = min(options.refine, count)
    best_others = np.argsort(screen_loss[1:], axis=0, kind="stable")[: refine - 1] + 1
    pick = np.concatenate([np.zeros((1, size), dtype=int), best_others], axis=0)  # (R, B)
    theta = screened[pick, np.arange(size)[None, :]]  # (R, B, 3)
    refined, refined_loss = _refine_on(chunk, False, theta, options.iterations)
    candidates = np.concatenate([refined, screened], axis=0).transpose(1, 0, 2)
    losses = np.concatenate([refined_loss, screen_loss], axis=0).T
    chosen, any_stable = _select_stable(chunk, candidates, losses)
    if options.polish_iterations > 0:
        polished, _ = _refine_on(chunk, True, chosen[None], options.polish_iterations)
        polished = polished[0]
        keep = (_max_real_of(chunk, polished[:, None, :])[:, 0] < 0.0) | ~any_stable
        chosen = np.where(keep[:, None], polished, chosen)
    return chosen


def _report_chunk(chunk: _Chunk, theta: np.ndarray, starts: int, iterations: int):
    """Every reported figure, on the reporting grid, for theta ``(B, 3)``."""
    final_gains = theta * chunk.scale
    y = np.asarray(
        simulate_batch(chunk.report_cases, jnp.asarray(final_gains), chunk.n_report, chunk.ring)
    )
    matrices = np.asarray(
        _closed_loop_matrices(chunk.stand_in, jnp.asarray(final_gains[:, None, :]))
    )
    return [
        _result(
            item,
            final_gains[i],
            theta[i],
            y[i],
            matrices[i, 0],
            chunk.n_stand_in,
            starts,
            iterations,
        )
        for i, item in enumerate(chunk.items)
    ]


def _run_chunk(items: list[_Prepared], options: TuneOptions) -> list[TuneResult]:
    chunk = _make_chunk(items, options.chunk_size)
    theta = _search_chunk(chunk, options)
    return _report_chunk(
        chunk, theta, options.starts, options.iterations + options.polish_iterations
    )


def _result(item: _Prepared, gains, theta, y_padded, matrix, n_pad, starts, iterations):
    case = item.case
    grid = item.report
    t = np.arange(grid.n_steps + 1) * grid.dt
    y = np.asarray(y_padded[: grid.n_steps + 1])
    y_target, _ = _target_on(case, grid, grid.n_steps)
    kp, ki = float(gains[0]), float(gains[1])
    kd = float(gains[2]) if case.structure != "PI" else 0.0
    # plant states, the integrator and (PIDF) the filter; padding and unused states are decoupled
    n = item.stand_in[0].shape[0]
    keep = list(range(n)) + ([n_pad] if ki != 0.0 else [])
    keep += [n_pad + 1] if case.structure == "PIDF" else []
    poles = np.linalg.eigvals(matrix[np.ix_(keep, keep)])
    stable = bool(np.all(poles.real < 0.0))
    if case.plant.delay > 0.0:
        # decide on the exact delay where the Nyquist test is conclusive, not on the stand-in
        exact = nyquist_stable(case.plant, kp, ki, kd, case.structure, case.tf, case.ts)
        stable = stable if exact is None else exact
    robust = margins(case.plant, kp, ki, kd, case.structure, case.tf, case.ts)
    effort = ControlEffort(math.inf, math.inf)
    if stable:
        effort = control_effort(t, y, kp, ki, kd, case.structure, case.tf)
        info = _step_info(y, t, _dc_gain(case.plant, kp, ki))
        at_cap = np.any((theta >= item.upper * (1 - 1e-9)) & (item.upper > item.lower))
        status = Status.GAIN_AT_UPPER_BOUND if at_cap else Status.SUCCESSFUL
        if case.ms_max is not None and robust.ms > case.ms_max * (1.0 + MS_TOLERANCE):
            status = Status.MS_LIMIT_EXCEEDED
        if not np.any(gains != 0.0):
            status = Status.ZERO_GAINS
    else:
        info = {"SettlingTime": math.inf, "Overshoot": math.inf, "RiseTime": math.inf}
        status = Status.NO_STABLE_SOLUTION
    return TuneResult(
        plant=case.plant,
        structure=case.structure,
        ts=case.ts,
        po=case.po,
        kp=kp,
        ki=ki,
        kd=kd,
        tf=case.tf,
        objective=float(np.trapezoid(np.abs(y_target - y), t)),
        iae=float(np.trapezoid(np.abs(1.0 - y), t)),
        settling_time=float(info["SettlingTime"]),
        overshoot=float(info["Overshoot"]),
        rise_time=float(info["RiseTime"]),
        poles=poles,
        stable=stable,
        status=status,
        dt=grid.dt,
        starts=starts,
        iterations=iterations,
        t=t,
        y=y,
        y_target=y_target,
        margins=robust,
        ms_max=case.ms_max,
        effort=effort,
    )


def _dc_gain(plant: Plant, kp: float, ki: float) -> float:
    """Closed-loop DC gain ``L(0)/(1 + L(0))`` of a stable loop: 1 with any integrator in C or G."""
    if ki > 0.0 or plant.den[-1] == 0.0:
        return 1.0
    loop_gain = kp * plant.num[-1] / plant.den[-1]
    return float(loop_gain / (1.0 + loop_gain))


def _step_info(y: np.ndarray, t: np.ndarray, final: float) -> dict[str, float]:
    """MATLAB ``stepinfo`` figures (2 % band) by ``control.step_info``.

    ``final`` is the closed loop's DC gain, as ``stepinfo(sys)`` uses. A loop that has not
    reached the band (or 90 % of the final value) within the horizon reports ``inf``, never NaN.
    """
    if final == 0.0:  # no control at all: the response never rises
        return {"SettlingTime": math.inf, "Overshoot": 0.0, "RiseTime": math.inf}
    try:
        with np.errstate(divide="ignore", invalid="ignore"):
            info = control.step_info(y, t, yfinal=final, SettlingTimeThreshold=0.02)
    except (IndexError, ValueError):  # python-control fails on a response that never rises
        return {"SettlingTime": math.inf, "Overshoot": 0.0, "RiseTime": math.inf}
    return {
        k: float(info[k]) if math.isfinite(float(info[k])) else math.inf
        for k in ("SettlingTime", "Overshoot", "RiseTime")
    }


def _worker_init(environments: Any) -> None:
    """Give this worker process its own environment (e.g. one GPU) before JAX starts."""
    import os

    os.environ.update(environments.get())


def _worker_chunk(cases: list[Case], options: TuneOptions) -> list[TuneResult]:
    return _run_chunk([_prepare(case, options) for case in cases], options)


def tune_cases(
    cases: Sequence[Case],
    options: TuneOptions | None = None,
    *,
    progress: bool = False,
    on_chunk: Callable[[list[int], list[TuneResult]], None] | None = None,
    workers: int = 1,
    worker_env: Sequence[dict[str, str]] | None = None,
) -> BatchResult:
    """Tune validated :class:`Case` objects, batching them into as few compiled calls as possible.

    Cases are grouped by kernel (with or without dead time) and run in chunks of
    ``options.chunk_size``. ``on_chunk(indices, results)`` is called after each chunk with the
    indices (into ``cases``) it finished, so a caller can write finished rows as they come.
    Returns the results in the order of ``cases``.

    ``workers > 1`` tunes chunks in that many fresh processes at once (``spawn``; each compiles
    its own programs, so this pays off on long runs). The chunk size is then capped so that
    every worker gets work. ``worker_env``, one mapping per worker, is put into each worker's
    environment before JAX starts there, e.g. ``[{"CUDA_VISIBLE_DEVICES": str(i)} for i in
    range(4)]`` to give each worker one GPU; the results are the same as with one process.
    """
    options = options or TuneOptions()
    if not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueError(f"workers={workers!r}: must be a positive integer")
    if worker_env is not None and len(worker_env) != workers:
        raise ValueError(
            f"worker_env: give one mapping per worker ({workers}), got {len(worker_env)}"
        )
    prepared = [_prepare(case, options) for case in cases]
    groups: dict[bool, list[int]] = {}
    for index, item in enumerate(prepared):
        groups.setdefault(item.case.plant.delay > 0.0, []).append(index)
    results: list[TuneResult | None] = [None] * len(prepared)
    size = options.chunk_size
    if workers > 1:
        size = max(1, min(size, -(-len(prepared) // workers)))
    chunks = [
        indices[start : start + size]
        for indices in groups.values()
        for start in range(0, len(indices), size)
    ]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(prepared), unit="case", desc="tuning")

    def finished(chunk: list[int], chunk_results: list[TuneResult]) -> None:
        for index, result in zip(chunk, chunk_results, strict=True):
            results[index] = result
        if on_chunk is not None:
            on_chunk(chunk, chunk_results)
        if bar is not None:
            bar.update(len(chunk))

    try:
        if workers == 1:
            for chunk in chunks:
                finished(chunk, _run_chunk([prepared[i] for i in chunk], options))
        else:
            _run_in_workers(chunks, cases, options, workers, worker_env, finished)
    finally:
        if bar is not None:
            bar.close()
    return BatchResult([r for r in results if r is not None])


def _run_in_workers(chunks, cases, options, workers, worker_env, finished) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    context = multiprocessing.get_context("spawn")
    environments = context.Queue()
    for env in worker_env or [{}] * workers:
        environments.put(dict(env))
    with ProcessPoolExecutor(
        workers, mp_context=context, initializer=_worker_init, initargs=(environments,)
    ) as pool:
        pending = {
            pool.submit(_worker_chunk, [cases[i] for i in chunk], options): chunk
            for chunk in chunks
        }
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    finished(pending.pop(future), future.result())
        except BaseException:
            for future in pending:
                future.cancel()
            raise


def evaluate(
    plant: PlantLike,
    kp: float,
    ki: float,
    kd: float = 0.0,
    *,
    ts: float | None = None,
    po: float | None = None,
    structure: str = "PID",
    tf: float | None = None,
    delay: float | None = None,
    target: tuple[Any, Any] | None = None,
) -> TuneResult:
    """Every figure of :func:`tune` for given gains, without optimising (e.g. pidtune's gains).

    ``ts``/``po`` (or ``target``) set the target and the horizon, as in :func:`tune`.

    >>> r = evaluate(([1], [1, 3, 3, 1]), 2.1751, 0.8474, 1.3958, ts=2.5, po=1.0)
    >>> round(r.iae, 4)
    1.2993
    """
    case = make_case(plant, ts, po, structure, tf=tf, delay=delay, target=target)
    return evaluate_cases([case], np.array([[kp, ki, kd]], dtype=np.float64))[0]


def evaluate_cases(cases: Sequence[Case], gains: Any) -> BatchResult:
    """Figures for given absolute gains ``(len(cases), 3)`` on each case's reporting grid."""
    gains = np.asarray(gains, dtype=np.float64)
    if gains.shape != (len(cases), 3) or not np.all(np.isfinite(gains)):
        raise ValueError(f"gains: need a finite array of shape ({len(cases)}, 3) (Kp, Ki, Kd)")
    options = TuneOptions()
    prepared = [_prepare(case, options) for case in cases]
    results: list[TuneResult] = []
    for index, item in enumerate(prepared):
        chunk = _make_chunk([item], 1)
        theta = gains[index : index + 1] / chunk.scale
        results.extend(_report_chunk(chunk, theta, 0, 0))
    return BatchResult(results)


def tune(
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
    **options: Any,
) -> TuneResult:
    """Tune one PI/PID/PIDF controller the SOSTIAE way (paper eqs. 1-4).

    Minimises the trapezoidal IAE between the closed-loop unit-step response and the second-order
    target of settling time ``ts`` (s, 2 % band) and overshoot ``po`` (%), over
    ``t = 0:dt:5 ts`` (``dt`` = 0.01 s, see :mod:`sostiae_jax.grid`), with gains in
    ``[lower, upper]``; keeps the best start whose closed loop is stable.

    Args:
      plant: ``control.TransferFunction``, SISO ``control.StateSpace``, ``(num, den)``
        (highest power first) or an expression such as ``"exp(-0.5*s)/(s+1)^2"``.
      ts: settling time in seconds. po: percent overshoot in [0, 100); 0 is critically damped.
      structure: ``"PI"``, ``"PID"`` (ideal, the paper's) or ``"PIDF"`` (needs ``tf``).
      tf: derivative filter time constant in seconds (PIDF).
      delay: input dead time in seconds, simulated exactly.
      target: ``(t, y)`` arrays of a target response instead of ``ts``/``po``.
      lower, upper: absolute gain bounds ``(Kp, Ki, Kd)``; default 0 and a cap of 100 in the
        normalised units of :func:`gain_scale`.
      ms_max: an upper limit on the maximum sensitivity ``max |1/(1 + C G)|`` (exact delay),
        enforced by a penalty on 300 frequencies; a result above it by more than 1 % gets the
        status ``ms_limit_exceeded``.
      **options: fields of :class:`TuneOptions` (``starts``, ``iterations``, ``seed``, ...).

    Returns:
      A :class:`~sostiae_jax.result.TuneResult`.

    >>> r = tune(([1], [1, 3, 3, 1]), ts=2.5, po=1.0)
    >>> round(r.kp, 2), round(r.ki, 2), round(r.kd, 2), round(r.iae, 3), r.stable
    (2.87, 1.17, 2.62, 0.955, True)
    """
    case = make_case(
        plant,
        ts,
        po,
        structure,
        tf=tf,
        delay=delay,
        target=target,
        lower=lower,
        upper=upper,
        name=name,
        ms_max=ms_max,
    )
    return tune_cases([case], TuneOptions(**options))[0]


def _as_list(value: Any, count: int, name: str) -> list[Any]:
    if isinstance(value, str) or value is None or np.ndim(value) == 0:
        return [value] * count
    values = list(value)
    if len(values) != count:
        raise ValueError(f"{name}: give one value or one per plant ({count}), got {len(values)}")
    return values


def tune_batch(
    plants: Sequence[PlantLike] | PlantLike,
    ts: Any,
    po: Any,
    structure: str | Sequence[str] = "PID",
    *,
    tf: Any = None,
    delays: Any = None,
    names: Sequence[str] | None = None,
    lower: Any = None,
    upper: Any = None,
    ms_max: float | None = None,
    progress: bool = False,
    workers: int = 1,
    **options: Any,
) -> BatchResult:
    """Tune every plant against every spec in one batched, compiled call.

    ``ts`` and ``po`` are broadcast against each other with NumPy rules (pass a meshgrid for a
    full design grid); the cases are all plants x all specs, plant-major: case
    ``i * n_specs + j`` is plant ``i`` with spec ``j``. ``structure``, ``tf``, ``delays`` and
    ``names`` take one value or one per plant. ``workers``: see :func:`tune_cases`. Other
    arguments as :func:`tune`.

    >>> batch = tune_batch([([1], [1, 1]), ([1], [1, 2, 1])], ts=2.5, po=[1.0, 5.0])
    >>> len(batch), batch.kp.shape, [r.po for r in batch]
    (4, (4,), [1.0, 5.0, 1.0, 5.0])
    """
    if isinstance(plants, str | Plant | control.TransferFunction | control.StateSpace) or (
        isinstance(plants, tuple) and len(plants) == 2 and np.ndim(plants[0]) == 1
    ):
        plants = [plants]
    plants = list(plants)  # type: ignore[arg-type]
    if not plants:
        raise ValueError("plants: give at least one plant")
    try:
        ts_arr, po_arr = np.broadcast_arrays(
            np.asarray(ts, dtype=float), np.asarray(po, dtype=float)
        )
    except ValueError:
        raise ValueError("ts, po: shapes do not broadcast; pass equal shapes or a scalar") from None
    specs = list(zip(ts_arr.ravel().tolist(), po_arr.ravel().tolist(), strict=True))
    count = len(plants)
    structures = _as_list(structure, count, "structure")
    tfs = _as_list(tf, count, "tf")
    delay_list = _as_list(delays, count, "delays")
    name_list = _as_list(names if names is not None else "", count, "names")
    cases = [
        make_case(p, t, o, s, tf=f, delay=d, lower=lower, upper=upper, name=n, ms_max=ms_max)
        for p, s, f, d, n in zip(plants, structures, tfs, delay_list, name_list, strict=True)
        for t, o in specs
    ]
    return tune_cases(cases, TuneOptions(**options), progress=progress, workers=workers)
