"""The search strategy of one chunk: starts, refinement, stable selection and polish.

Per problem (``P`` of a chunk, each one or more lanes):

1. *screen*: the objective at ``starts`` points on the search grid (the paper's zero start and
   log-uniform random ones, normalised gains);
2. *refine*: projected Gauss-Newton (:mod:`sostiae_jax.gauss_newton`) from the zero start and the
   ``refine - 1`` best others, on the search grid;
3. *rank on the grid that decides*: the refined candidates are evaluated on the reporting grid,
   where every figure is reported, so that a basin that only looks best on the coarse grid does
   not win; the best candidate whose closed loop is stable (every member's) is kept
   (:mod:`sostiae_jax.stability`);
4. *hop* (problems whose objective is known to have narrow or run-away basins only, see
   :attr:`sostiae_jax.batching.Prepared.hard`: right-half-plane poles or zeros, a lightly damped
   pair, a 2-DOF controller): basins that no screened start falls into (an unstable FOPDT: a second
   basin 3.5 % lower, reached from under one start in 64; 2-DOF PID with ``c = 0`` on 1/(s+1)^3: 5 %
   lower at the gain cap; ``tests/test_search.py``), so ``hops`` rounds of basin hopping follow:
   ``starts`` points scattered around the best point by factors of up to :data:`HOP_SPREAD` per
   gain, the ``refine`` best refined, the best stable one kept if it is lower on the reporting grid;
5. *polish*: Gauss-Newton on the reporting grid from there until it converges (at most
   ``polish_iterations``); the polished point is kept if it is still stable.

``method="optax"`` replaces step 2 and 4 by projected gradient steps
(:mod:`sostiae_jax.gradient_search`).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import numpy as np

from .batching import Chunk, Group, _put
from .case import TuneOptions
from .gauss_newton import aggregate, gauss_newton_step, linearise_step, projected_gauss_newton
from .interrupt import check
from .objective import linearise, objective
from .stability import loop_batch, stability_margin

__all__ = [
    "SearchOutcome",
    "start_points",
    "objective_values",
    "refine",
    "stable_candidates",
    "search_chunk",
]

#: Relative gain below which a polish iteration counts as no progress, and how many such
#: tries in a row freeze a problem. The polish's Newton steps settle in a few iterations, so
#: two tries settle it: with four, the 264-case grid's polish spent 2644 lane-evaluations
#: against 2027 and its second call took 2.89 s against 2.55 s (medians of 5,
#: ``benchmarks/search_knobs.py``, 2026-12-15); 3 of the 264 objectives higher by 2.6e-6 at
#: most, none lower.
POLISH_TOLERANCE = 1e-9
POLISH_PATIENCE = 2
#: Basin hopping scatters points around the best by factors in [1/HOP_SPREAD, HOP_SPREAD].
HOP_SPREAD = 8.0


@dataclass
class SearchOutcome:
    """What the search found for the problems of a chunk: theta ``(P, 3)``, whether any
    candidate was stable ``(P,)``, and the objective evaluations it spent."""

    theta: np.ndarray
    any_stable: np.ndarray
    evaluations: int


#: The random starts are log-uniform in [START_LOW, START_HIGH] (normalised gains): wide, because
#: a plant with dynamics much faster than Ts (an unstable pole, a short dead time) can have its
#: optimum at normalised gains of 50 (measured: an unstable FOPDT, tests/test_search.py).
START_LOW, START_HIGH = 0.02, 50.0


def start_points(options: TuneOptions) -> np.ndarray:
    """``(starts, 3)`` normalised starting gains: zero, then log-uniform in
    [:data:`START_LOW`, :data:`START_HIGH`]."""
    rng = np.random.default_rng(options.seed)
    low, high = np.log(START_LOW), np.log(START_HIGH)
    starts = np.exp(rng.uniform(low, high, size=(options.starts, 3)))
    starts[0] = 0.0
    return starts


def _lane_problems(group: Group) -> np.ndarray:
    return np.array([problem for problem, _ in group.slots])


def objective_values(chunk: Chunk, role: str, theta: np.ndarray) -> np.ndarray:
    """The (aggregate) objective of every problem at theta ``(G, P, 3)`` -> ``(G, P)``."""
    points = theta.shape[0]
    values = []
    check()
    for group in chunk.groups:
        batch = group.batch(role)
        lane_theta = _put(theta[:, _lane_problems(group)])
        values.append(np.asarray(objective(batch.arrays, lane_theta, batch.spec)).reshape(-1))
    return aggregate(np.concatenate(values), chunk.members(points)).reshape(points, chunk.size)


#: Converged lanes are left out of the evaluations once the active ones fit in half of those
#: evaluated, then in a quarter, 1/16 and 1/64 (the divisors; a ladder of batch sizes, at least
#: :data:`MIN_COMPACT`, each at most half the one before: :func:`compaction_ladder`), so that a
#: few slow lanes do not cost the whole batch (the polish's tail: 10 of 256 lanes still active
#: after 55 iterations, measured on the paper's plants, benchmarks/README.md). Each size is one
#: more compiled program (1-3 s in a fresh process, loaded from the program store in about
#: 0.1 s after that), so batches of 64 lanes or fewer are never compacted (the 264-case grid
#: ran as fast with a floor of 64 as with 8: 5.5 s vs 5.75 s warm). The half step pays for its
#: program: the 264-case grid's polish (288 lanes, still 129-213 active for three iterations)
#: went 288 -> 72 lanes without it, and its second call took 2.89 s (median of 5) without
#: against 2.69 s with it, objectives identical (``benchmarks/search_knobs.py``, 2026-12-15).
COMPACTION = (2, 4, 16, 64)
MIN_COMPACT = 64


def compaction_ladder(total: int) -> list[int]:
    """The batch sizes below ``total`` lanes that refine compacts to: ``total / k`` for the
    divisors ``k`` of :data:`COMPACTION`, at least :data:`MIN_COMPACT`, each at most half the
    size before it (a level that saves less costs a compiled program for little: 320 lanes go
    to 160 and 80, not on to 64)."""
    ladder: list[int] = []
    for divisor in COMPACTION:
        size = max(MIN_COMPACT, -(-total // divisor))
        if size <= (ladder[-1] if ladder else total) // 2:
            ladder.append(size)
    return ladder


class _Compacted:
    """The lanes of a single-group chunk evaluated at one level of the compaction ladder."""

    def __init__(self, batch, lanes: np.ndarray, size: int):
        self.lanes = lanes  # flattened (point, problem) lanes, padded by repeating the first
        problems = lanes % size  # gathered on the host: an eager gather compiles per leaf
        self.arrays = jax.tree_util.tree_map(
            lambda leaf: jax.device_put(np.asarray(leaf)[problems]), batch.arrays
        )
        self.weights = jax.device_put(batch.weights[:, problems])
        self.quadratic = (
            None if batch.quadratic is None else jax.device_put(batch.quadratic[:, problems])
        )


def refine(
    chunk: Chunk,
    role: str,
    theta: np.ndarray,
    iterations: int,
    tolerance: float = 1e-10,
    patience: int = 4,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Projected Gauss-Newton from theta ``(G, P, 3)`` on the ``role`` grid (``tolerance``,
    ``patience``: see :func:`~sostiae_jax.gauss_newton.projected_gauss_newton`).

    Returns ``(theta (G, P, 3), f (G, P), evaluations)``.
    """
    points = theta.shape[0]
    members = chunk.members(points)
    lower = np.tile(chunk.lower, (points, 1))
    upper = np.tile(chunk.upper, (points, 1))
    tiled = []
    for group in chunk.groups:
        quadratic = group.batch(role).quadratic
        tiled.append(
            (
                np.tile(group.batch(role).weights, (1, points)),
                None if quadratic is None else np.tile(quadratic, (1, points)),
            )
        )
    total = points * chunk.size
    newton = role == "report"  # the polish: Newton on the interpolated model (gauss_newton)
    ladder = compaction_ladder(total)
    compacted: list[_Compacted] = []

    if members is None:  # single-lane problems of one group: the step is computed on device
        device_weights = _put(tiled[0][0])
        device_quadratic = None if tiled[0][1] is None else _put(tiled[0][1])

    def evaluate_all(flat: np.ndarray):
        current = flat.reshape(points, chunk.size, 3)
        if members is None:
            batch = chunk.groups[0].batch(role)
            f, step = linearise_step(
                batch.arrays,
                _put(current),
                batch.spec,
                device_weights,
                device_quadratic,
                lower,
                upper,
                newton=newton,
            )
            return np.asarray(f), np.asarray(step)
        models = []
        for group, (weights, quadratic) in zip(chunk.groups, tiled, strict=True):
            batch = group.batch(role)
            lane_theta = _put(current[:, _lane_problems(group)])
            lin = linearise(batch.arrays, lane_theta, batch.spec)
            models.append((lin, weights, quadratic))
        f_lanes = np.concatenate([np.asarray(lin.f).reshape(-1) for lin, _, _ in models])
        step = gauss_newton_step(models, flat, lower, upper, members)
        return aggregate(f_lanes, members), step

    def evaluate(flat: np.ndarray, active: np.ndarray):
        check()
        live = np.nonzero(active)[0]
        if members is not None or not ladder or live.size > ladder[0]:
            if not compacted:
                return evaluate_all(flat)
        fits = [size for size in ladder if size >= live.size]
        if fits and (not compacted or fits[-1] < compacted[-1].lanes.size):
            size = fits[-1]
            lanes = np.concatenate([live, np.full(size - live.size, live[0])])
            compacted.append(_Compacted(chunk.groups[0].batch(role), lanes, chunk.size))
        part = compacted[-1]
        batch = chunk.groups[0].batch(role)
        f_part, step_part = linearise_step(
            part.arrays,
            _put(flat[part.lanes][None]),
            batch.spec,
            part.weights,
            part.quadratic,
            lower[part.lanes],
            upper[part.lanes],
            newton=newton,
        )
        f = np.full(total, np.inf)
        step = np.zeros_like(flat)
        f[part.lanes] = np.asarray(f_part)
        step[part.lanes] = np.asarray(step_part)
        return f, step

    flat, f, evaluations = projected_gauss_newton(
        evaluate,
        theta.reshape(-1, 3),
        lower,
        upper,
        iterations,
        patience=patience,
        tolerance=tolerance,
    )
    return flat.reshape(theta.shape), f.reshape(points, chunk.size), evaluations


def _loops(group: Group):
    if group.loops is None:
        group.loops = loop_batch(group.members)
    return group.loops


def stable_candidates(chunk: Chunk, candidates: np.ndarray) -> np.ndarray:
    """``(P, C)``: whether every member's loop is stable at each candidate ``(P, C, 3)``."""
    stable = np.ones(candidates.shape[:2], dtype=bool)
    for group in chunk.groups:
        problems = _lane_problems(group)
        gains = candidates[problems] * chunk.scale[problems][:, None, :]
        lane_stable = stability_margin(_loops(group), gains) < 0.0
        np.logical_and.at(stable, problems, lane_stable)
    return stable


def _select(chunk: Chunk, candidates: np.ndarray, losses: np.ndarray):
    """Per problem, the candidate ``(P, C, 3)`` of least loss among the stable ones, and
    whether there was one (else the least-loss candidate)."""
    stable = stable_candidates(chunk, candidates)
    finite = np.where(np.isfinite(losses), losses, np.inf)
    ranked = np.where(stable, finite, np.inf)
    any_stable = np.isfinite(ranked).any(axis=1)
    pick = np.where(any_stable, ranked.argmin(axis=1), finite.argmin(axis=1))
    return candidates[np.arange(chunk.size), pick], any_stable


def _refine_best(chunk: Chunk, points: np.ndarray, count: int, iterations: int):
    """Screen ``points (S, P, 3)`` on the search grid, refine the ``count`` best there and
    evaluate them on the reporting grid: ``(refined (count, P, 3), decided (count, P),
    evaluations)``."""
    loss = objective_values(chunk, "search", points)
    best = np.argsort(loss, axis=0, kind="stable")[:count]
    theta = points[best, np.arange(chunk.size)[None, :]]
    refined, _, evaluations = refine(chunk, "search", theta, iterations)
    return refined, objective_values(chunk, "report", refined), evaluations


def hop_points(chunk: Chunk, options: TuneOptions, chosen: np.ndarray, round_: int) -> np.ndarray:
    """Round ``round_``'s ``options.starts`` points ``(S, P, 3)`` scattered log-uniformly within
    a factor :data:`HOP_SPREAD` of ``chosen (P, 3)`` (seeded; a gain at zero is lifted to
    :data:`START_LOW` first), clipped to the bounds."""
    floor = np.where(chunk.upper > chunk.lower, START_LOW, 0.0)
    rng = np.random.default_rng([options.seed, round_ + 1])
    spread = np.log(HOP_SPREAD)
    factors = np.exp(rng.uniform(-spread, spread, size=(options.starts, 1, 3)))
    return np.clip(np.maximum(chosen, floor)[None] * factors, chunk.lower, chunk.upper)


def _hop(chunk: Chunk, options: TuneOptions, chosen: np.ndarray, value: np.ndarray):
    """Rounds of basin hopping around ``chosen (P, 3)`` (reporting-grid objective ``value``)."""
    evaluations = 0
    count = min(options.refine, options.starts)
    for round_ in range(options.hops):
        points = hop_points(chunk, options, chosen, round_)
        refined, decided, spent = _refine_best(chunk, points, count, options.iterations)
        evaluations += spent
        candidate, stable = _select(chunk, refined.transpose(1, 0, 2), decided.T)
        better = stable & (
            np.min(
                np.where(stable_candidates(chunk, refined.transpose(1, 0, 2)), decided.T, np.inf),
                axis=1,
            )
            < value
        )
        chosen = np.where(better[:, None], candidate, chosen)
        value = np.where(better, objective_values(chunk, "report", chosen[None])[0], value)
    return chosen, evaluations


def search_chunk(chunk: Chunk, options: TuneOptions) -> SearchOutcome:
    """Screen, refine, rank on the reporting grid, select the best stable, (hop,) polish."""
    if options.method == "optax":
        from .gradient_search import search_chunk_optax

        return search_chunk_optax(chunk, options)
    starts = start_points(options)
    screened = np.clip(starts[:, None, :], chunk.lower[None], chunk.upper[None])  # (S, P, 3)
    screen_loss = objective_values(chunk, "search", screened)
    refine_count = min(options.refine, starts.shape[0])
    best = np.argsort(screen_loss[1:], axis=0, kind="stable")[: refine_count - 1] + 1
    pick = np.concatenate([np.zeros((1, chunk.size), dtype=int), best], axis=0)  # (R, P)
    theta = screened[pick, np.arange(chunk.size)[None, :]]
    refined, _, evaluations = refine(chunk, "search", theta, options.iterations)
    decided = objective_values(chunk, "report", refined)  # (R, P) on the grid that decides
    chosen, any_stable = _select(chunk, refined.transpose(1, 0, 2), decided.T)
    if not np.all(any_stable):  # fall back on the screened points for those problems
        screened_report = objective_values(chunk, "report", screened)
        fallback, fallback_stable = _select(chunk, screened.transpose(1, 0, 2), screened_report.T)
        use = ~any_stable & fallback_stable
        chosen = np.where(use[:, None], fallback, chosen)
        any_stable = any_stable | fallback_stable
    if chunk.hard and options.hops > 0:
        value = objective_values(chunk, "report", chosen[None])[0]
        value = np.where(any_stable, value, np.inf)
        chosen, spent = _hop(chunk, options, chosen, value)
        evaluations += spent
        any_stable = any_stable | stable_candidates(chunk, chosen[:, None, :])[:, 0]
    if options.polish_iterations > 0:
        polished, _, spent = refine(
            chunk,
            "report",
            chosen[None],
            options.polish_iterations,
            POLISH_TOLERANCE,
            POLISH_PATIENCE,
        )
        evaluations += spent
        keep = stable_candidates(chunk, polished[0][:, None, :])[:, 0] | ~any_stable
        chosen = np.where(keep[:, None], polished[0], chosen)
    return SearchOutcome(chosen, any_stable, evaluations)
