"""The search strategy of one chunk: starts, refinement, stable selection and polish.

Per problem (``P`` of a chunk, each one or more lanes):

1. *screen*: the objective at ``starts`` points on the search grid (the paper's zero start and
   log-uniform random ones, normalised gains; by the refinement's own program where it runs in
   tiles, :func:`search_values`);
2. *refine*: projected Gauss-Newton (:mod:`sostiae_jax.gauss_newton`) from the zero start and the
   ``refine - 1`` best others, on the search grid;
3. *rank on the grid that decides*: the refined candidates are evaluated on the reporting grid,
   where every figure is reported, so that a basin that only looks best on the coarse grid does
   not win (by the polish's own program where it can, :func:`report_values`); the best
   candidate whose closed loop is stable (every member's) is kept (:mod:`sostiae_jax.stability`);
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

from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import numpy as np

from .batching import Chunk, Group, _put
from .case import TuneOptions
from .gauss_newton import aggregate, gauss_newton_step, linearise_step, projected_gauss_newton
from .interrupt import check
from .objective import linearise, objective, shifted_points
from .stability import loop_batch, stability_margin

__all__ = [
    "SearchOutcome",
    "start_points",
    "objective_values",
    "point_blocks",
    "refine",
    "search_values",
    "polish_ranks",
    "report_values",
    "pack_tiles",
    "stable_candidates",
    "search_chunk",
    "later_warm_ups",
]

#: Relative gain below which a polish iteration counts as no progress, and how many such
#: tries in a row freeze a problem. The polish's Newton steps settle in a few iterations, so
#: two tries settle it: with four, the 264-case grid's polish spent 2644 lane-evaluations
#: against 2027 and its second call took 2.89 s against 2.55 s (medians of 5,
#: ``benchmarks/search_knobs.py``, 2026-12-15); 3 of the 264 objectives higher by 2.6e-6 at
#: most, none lower.
POLISH_TOLERANCE = 1e-9
POLISH_PATIENCE = 2
#: The same for the refinement on the search grid (:func:`refine`'s defaults, read at call
#: time).
REFINE_TOLERANCE = 1e-10
REFINE_PATIENCE = 4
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


#: :func:`objective_values` evaluates at most about this many lanes (points x lanes) per call,
#: in blocks of points of one shape (the last padded by repeating its last point): the 64
#: screened points of the 264-case grid (288 lanes, 18432 in all) took 180 ms in one call and
#: 82-90 ms in calls of 1152-2304 lanes (4-8 points), whose responses stay in cache
#: (``benchmarks/step_timing.py --screen``, 2026-12-15). (A chunk whose refinement runs in
#: tiles is now screened by the refinement's program instead, :func:`search_values`.)
OBJECTIVE_LANES = 2048


def point_blocks(points: int, lanes: int) -> tuple[int, int]:
    """``(calls, points per call)`` for :func:`objective_values`: at most about
    :data:`OBJECTIVE_LANES` lanes per call (at least one point), the points spread evenly."""
    calls = -(-points // max(1, OBJECTIVE_LANES // max(lanes, 1)))
    return calls, -(-points // calls)


def _objective_blocks(chunk: Chunk, role: str, theta: np.ndarray):
    """Per group of ``chunk``: its ``role`` batch and the blocks of theta ``(G, P, 3)`` that
    :func:`objective_values` evaluates, ``(points per call, group lanes, 3)`` each (the last
    padded by repeating its last point)."""
    points = theta.shape[0]
    for group in chunk.groups:
        lane_theta = theta[:, _lane_problems(group)]
        calls, per_call = point_blocks(points, lane_theta.shape[1])
        padded = np.concatenate(
            [lane_theta, np.repeat(lane_theta[-1:], calls * per_call - points, axis=0)]
        )
        yield group.batch(role), [padded[k * per_call : (k + 1) * per_call] for k in range(calls)]


def objective_values(chunk: Chunk, role: str, theta: np.ndarray) -> np.ndarray:
    """The (aggregate) objective of every problem at theta ``(G, P, 3)`` -> ``(G, P)``."""
    points = theta.shape[0]
    values = []
    check()

    def block(batch, padded: np.ndarray) -> np.ndarray:
        return np.asarray(objective(batch.arrays, _put(padded), batch.spec))

    for batch, blocks in _objective_blocks(chunk, role, theta):
        calls = [partial(block, batch, padded) for padded in blocks]
        with _tile_pool(len(calls) > 1) as pool:  # the blocks on threads, as tiles
            value = np.concatenate(run_calls(calls, pool))[:points]
        values.append(value.reshape(-1))
    return aggregate(np.concatenate(values), chunk.members(points)).reshape(points, chunk.size)


#: A chunk of single-lane problems with more lanes than this (points x problems) is evaluated
#: in tiles of that many lanes: the refinement on the search grid (REFINE_TILE) and the polish
#: on the reporting grid (POLISH_TILE). Every tile is one call of the same compiled program,
#: whatever the chunk's size, and converged lanes are left out by packing the active ones into
#: fewer tiles once they fit (:func:`pack_tiles`), so a few slow lanes do not cost the whole
#: batch (the polish's tail: 1-22 of 288 lanes still active for its last 8 iterations on the
#: 264-case grid). Small tiles are also faster per lane: a polish evaluation (objective,
#: linearisation and Newton step on 5121 + 2001 samples) takes 177-190 us per lane at 48-96
#: lanes and 272 us at 288, a refinement evaluation 25-28 us per lane at 192-864 lanes
#: (``benchmarks/step_timing.py --lanes``, 2026-12-15). Chunks at most one tile long, or at
#: most WHOLE_LANES lanes, run whole, as one program of their own size: a batch of 64 lanes
#: (the largest small batch, see batching.SMALL_STEP) would take two polish tiles of 48,
#: 2 x 8.5 ms per evaluation against 11.8 ms whole (the same timings).
REFINE_TILE = 288
POLISH_TILE = 48
WHOLE_LANES = 64
#: The Gauss-Newton loops leave a chunk's padding problems at their starts (see :func:`refine`):
#: set (a)'s refinement 24427 -> 22195 lane-evaluations, its polish 1645 -> 1549, every result
#: bit-identical (``benchmarks/search_knobs.py '{"search.FREEZE_PADDING": false}' '{}'``).
FREEZE_PADDING = True


#: The tiles of one Gauss-Newton evaluation (and the blocks of points of one objective
#: evaluation) run on this many threads at once: XLA's CPU client runs the calls that one thread
#: dispatches one after another, so tiles sent together from one thread took as long as one
#: after another (``benchmarks/step_timing.py --concurrent 1 2 3 4 6``, 2026-12-16 00:3x UTC, a
#: slow period of the VM: refinement tiles of 288 lanes 8.3 / 18.5 / 27.0 / 35.2 / 56.1 ms from
#: one thread, 8.5 / 12.5 / 19.5 / 27.0 / 36.9 ms from two; polish tiles of 48 lanes 12.2 /
#: 29.1 / 35.4 / 47.6 / 68.5 ms against 11.9 / 23.2 / 27.8 / 37.1 / 60.9 ms). Each tile is the
#: same computation on any thread, so the results are bit-identical.
TILE_THREADS = 2


def run_calls(calls: Sequence[Callable[[], Any]], pool: ThreadPoolExecutor | None) -> list[Any]:
    """The results of ``calls`` (each a jitted call read back to host arrays), in order: on
    ``pool``'s threads when there are several and a pool, else one after another."""
    if pool is None or len(calls) < 2:
        return [call() for call in calls]
    return list(pool.map(lambda call: call(), calls))


@contextmanager
def _tile_pool(several: bool) -> Iterator[ThreadPoolExecutor | None]:
    """A pool of :data:`TILE_THREADS` threads for one evaluation loop (none for a single call
    or one thread), shut down when the loop ends."""
    if not several or TILE_THREADS < 2:
        yield None
        return
    with ThreadPoolExecutor(TILE_THREADS) as pool:
        yield pool


def pack_tiles(live: np.ndarray, size: int) -> np.ndarray:
    """The lanes ``live`` cut into ``(tiles, size)``, the last tile padded with copies of the
    first lane (its results are that lane's)."""
    count = -(-live.size // size)
    return np.concatenate([live, np.full(count * size - live.size, live[0])]).reshape(count, size)


class _Tile:
    """Some lanes (flattened ``(point, problem)`` indices) of a single-group chunk, with their
    arrays and bounds gathered (on the host: an eager gather would compile per leaf) and placed
    in one transfer. Those depend only on the lanes' problems: with a ``cache`` (a dict), a
    tile of the same problems in the same order reuses the placed arrays (a tile of the
    reporting grid takes 3-4 ms to gather and place)."""

    def __init__(self, batch, lanes: np.ndarray, problems: int, lower, upper, cache=None):
        self.lanes = lanes
        owner = lanes % problems  # the problem of each lane
        key = owner.tobytes()
        if cache is not None and key in cache:
            self.arrays, self.weights, self.quadratic, self.lower, self.upper = cache[key]
            return
        host = (
            jax.tree_util.tree_map(lambda leaf: np.asarray(leaf)[owner], batch.arrays),
            batch.weights[:, owner],
            None if batch.quadratic is None else batch.quadratic[:, owner],
            lower[lanes],
            upper[lanes],
        )
        placed = jax.device_put(host)
        self.arrays, self.weights, self.quadratic, self.lower, self.upper = placed
        if cache is not None:
            cache[key] = placed


class _Refinement:
    """The evaluations of :func:`refine` of ``points`` points per problem of ``chunk`` on the
    ``role`` grid: one jitted call for a chunk of single-lane problems, in tiles for one longer
    than a tile, per group with the step on the host for several-member problems."""

    def __init__(self, chunk: Chunk, role: str, points: int, tiles: dict | None = None):
        self.chunk, self.role, self.points = chunk, role, points
        self.tile_cache = tiles  # placed tiles shared with the chunk's other evaluations
        self._rows: list | None = None  # (see _model_rows)
        self.members = chunk.members(points)
        self.lower = np.tile(chunk.lower, (points, 1))
        self.upper = np.tile(chunk.upper, (points, 1))
        self.total = points * chunk.size
        self.newton = role == "report"  # the polish: Newton on the interpolated model
        self.size = POLISH_TILE if self.newton else REFINE_TILE
        self.in_tiles = self.members is None and self.total > max(self.size, WHOLE_LANES)
        self.tiles: list[_Tile] = []
        self.pool: ThreadPoolExecutor | None = None
        if self.members is None and not self.in_tiles:  # single-lane problems: step on device
            weights, quadratic = self._model_rows()[0]
            self.device_weights = _put(weights)
            self.device_quadratic = None if quadratic is None else _put(quadratic)

    def _call(
        self,
        theta: np.ndarray,
        tile: _Tile | None = None,
        values_only: bool = False,
        shifted: np.ndarray | None = None,
    ) -> tuple[tuple, dict]:
        """``(args, keywords)`` of :func:`linearise_step` at theta ``(G, L, 3)`` (host), for
        ``tile`` or the whole chunk: on the reporting grid with ``values_only`` (always
        passed, so that the polish and the ranking meet one program), elsewhere with the three
        other points ``shifted (3, G, L, 3)`` (by default the forward differences', always
        passed, so that the refinement and the screen meet one program)."""
        batch = self.chunk.groups[0].batch(self.role)
        keywords: dict[str, Any] = {"newton": self.newton, "values_only": np.bool_(values_only)}
        if self.newton:
            placed = _put(theta)
        else:
            others = shifted_points(theta) if shifted is None else shifted
            placed, keywords["shifted"] = jax.device_put((np.asarray(theta), np.asarray(others)))
        args: tuple
        if tile is None:
            weights, quadratic = self.device_weights, self.device_quadratic
            args = (batch.arrays, placed, batch.spec, weights, quadratic, self.lower, self.upper)
        else:
            args = (tile.arrays, placed, batch.spec, tile.weights, tile.quadratic)
            args += (tile.lower, tile.upper)
        return args, keywords

    def _model_rows(self) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Per group, the model's ``(weights, quadratic)`` repeated for the points (for a
        whole chunk or per group; tiles gather their own, see :class:`_Tile`)."""
        if self._rows is None:
            self._rows = []
            for group in self.chunk.groups:
                batch = group.batch(self.role)
                quadratic = batch.quadratic
                self._rows.append(
                    (
                        np.tile(batch.weights, (1, self.points)),
                        None if quadratic is None else np.tile(quadratic, (1, self.points)),
                    )
                )
        return self._rows

    def _groups(self, flat: np.ndarray):
        """Per group: the :func:`linearise` arguments at ``flat``, the model's weights."""
        current = flat.reshape(self.points, self.chunk.size, 3)
        for group, (weights, quadratic) in zip(self.chunk.groups, self._model_rows(), strict=True):
            batch = group.batch(self.role)
            lane_theta = _put(current[:, _lane_problems(group)])
            yield (batch.arrays, lane_theta, batch.spec), weights, quadratic

    def evaluate(self, flat: np.ndarray, active: np.ndarray, values_only: bool = False):
        """``(f, step)`` at ``flat`` ``(G P, 3)`` (see :func:`projected_gauss_newton`);
        ``values_only``: ``f`` alone (a zero step), by the same program (single-lane problems
        on the reporting grid, see :func:`report_values`)."""
        check()
        if self.in_tiles:
            return self._evaluate_tiles(flat, active, values_only)
        if self.members is None:
            theta = flat.reshape(self.points, self.chunk.size, 3)
            args, keywords = self._call(theta, values_only=values_only)
            f, step, _ = linearise_step(*args, **keywords)
            return np.asarray(f), np.asarray(step)
        models = [(linearise(*args), w, q) for args, w, q in self._groups(flat)]
        f_lanes = np.concatenate([np.asarray(lin.f).reshape(-1) for lin, _, _ in models])
        step = gauss_newton_step(models, flat, self.lower, self.upper, self.members)
        return aggregate(f_lanes, self.members), step

    def _evaluate_tiles(self, flat: np.ndarray, active: np.ndarray, values_only: bool):
        live = np.nonzero(active)[0]
        size, tiles = self.size, self.tiles
        touched = [tile for tile in tiles if active[tile.lanes].any()]
        if not tiles or len(touched) > -(-live.size // size):  # (re)pack the active lanes
            batch = self.chunk.groups[0].batch(self.role)
            cache = None if tiles else self.tile_cache  # (a first packing's tiles only)
            tiles[:] = [
                _Tile(batch, lanes, self.chunk.size, self.lower, self.upper, cache)
                for lanes in pack_tiles(live, size)
            ]
            touched = list(tiles)

        def evaluate_tile(tile: _Tile):
            args, keywords = self._call(flat[tile.lanes][None], tile, values_only)
            f_tile, step_tile, _ = linearise_step(*args, **keywords)
            return np.asarray(f_tile), np.asarray(step_tile)

        f = np.full(self.total, np.inf)  # lanes left out are frozen: their values are not used
        step = np.zeros_like(flat)
        outputs = run_calls([partial(evaluate_tile, tile) for tile in touched], self.pool)
        for tile, (f_tile, step_tile) in zip(touched, outputs, strict=True):
            f[tile.lanes] = f_tile
            step[tile.lanes] = step_tile
        return f, step

    def values(self, points: np.ndarray) -> np.ndarray:
        """The objective at points ``(S, P, 3)`` of every problem, ``(S, P)``, by the
        evaluations' own tile program (single-lane problems in tiles, on a grid without a
        model simulated apart, see :func:`search_values`): four points per lane and call, in
        the slots of theta and its three shifted points; the last call padded with the last
        point."""
        count, problems = points.shape[0], self.chunk.size
        calls = -(-count // 4)
        padded = np.concatenate([points, np.repeat(points[-1:], 4 * calls - count, axis=0)])
        batch = self.chunk.groups[0].batch(self.role)
        tiles = [
            _Tile(batch, lanes, problems, self.lower, self.upper, self.tile_cache)
            for lanes in pack_tiles(np.arange(problems), self.size)
        ]
        jobs = [(tile, k) for k in range(calls) for tile in tiles]

        def evaluate(job) -> np.ndarray:
            tile, k = job
            block = padded[4 * k : 4 * k + 4, tile.lanes % problems]  # (4, tile lanes, 3)
            args, keywords = self._call(block[:1], tile, values_only=True, shifted=block[1:, None])
            return np.asarray(linearise_step(*args, **keywords)[2])  # (4, tile lanes)

        check()
        out = np.empty((4 * calls, problems))
        outputs = run_calls([partial(evaluate, job) for job in jobs], self.pool)
        for (tile, k), value in zip(jobs, outputs, strict=True):
            out[4 * k : 4 * k + 4, tile.lanes % problems] = value
        return out[:count]

    def warm(self) -> None:
        """Make ready the programs of the evaluations (see :meth:`_setup._Program.warm`), at
        the lower bounds (any point has the same programs)."""
        flat = self.lower.copy()
        if self.in_tiles:
            batch = self.chunk.groups[0].batch(self.role)
            lanes = pack_tiles(np.arange(self.total), self.size)[0]
            tile = _Tile(batch, lanes, self.chunk.size, self.lower, self.upper)
            args, keywords = self._call(flat[tile.lanes][None], tile)
            linearise_step.warm(*args, **keywords)
        elif self.members is None:
            args, keywords = self._call(flat.reshape(self.points, self.chunk.size, 3))
            linearise_step.warm(*args, **keywords)
        else:
            for args, _, _ in self._groups(flat):
                linearise.warm(*args)


def search_values(chunk: Chunk, options: TuneOptions, points: np.ndarray) -> np.ndarray:
    """The objective on the search grid at points ``(S, P, 3)`` -> ``(S, P)`` (the screen).

    Where the refinement runs in tiles (single-lane problems of one simulator, more lanes than
    a tile), by the refinement's own program (four points per lane and call,
    :meth:`_Refinement.values`), so that a cold process compiles no objective program for
    the search grid; otherwise (problems with members, small chunks) by
    :func:`objective_values`, whose one call for all the points of a small chunk is the
    faster there (set (b)'s dead-time chunks: the kernel's steps run one after another
    whatever the lanes, ``benchmarks/README.md``)."""
    refinement = _Refinement(chunk, "search", min(options.refine, options.starts))
    if not refinement.in_tiles:
        return objective_values(chunk, "search", points)
    with _tile_pool(True) as refinement.pool:
        return refinement.values(points)


def polish_ranks(chunk: Chunk, options: TuneOptions) -> bool:
    """Whether the polish's program also ranks ``chunk``'s candidates on the reporting grid
    (:func:`report_values`): a polish, single-lane problems of one simulator, and loops
    without dead time (whose polish simulates its primal apart from its model, see
    :func:`~sostiae_jax.gauss_newton.linearise_step`)."""
    if options.polish_iterations == 0 or chunk.members(1) is not None:
        return False
    return chunk.groups[0].members[0].kind == "lanes"


def report_values(
    chunk: Chunk, options: TuneOptions, theta: np.ndarray, tiles: dict | None = None
) -> np.ndarray:
    """The objective on the reporting grid at theta ``(G, P, 3)`` -> ``(G, P)``.

    Where :func:`polish_ranks`, by the polish's own program (its objective alone,
    ``values_only``), in the polish's layout: its tiles (``tiles``: their cache, shared with
    the polish, see :class:`_Tile`), or the whole chunk one point at a time. A cold process
    then compiles no objective program for the reporting grid: set (a)'s cold ``tune-batch``
    processes 5.6 -> 5.2 s (medians of 4, side by side, ``benchmarks/versions.py
    --process``), its warm calls as fast, every result the same to 2.5e-15
    (``benchmarks/README.md``). Otherwise :func:`objective_values`.
    """
    if not polish_ranks(chunk, options):
        return objective_values(chunk, "report", theta)
    points = theta.shape[0]
    polish = _Refinement(chunk, "report", 1)  # the polish's own layout
    if polish.in_tiles:
        evaluation = _Refinement(chunk, "report", points, tiles)
        every = np.ones(points * chunk.size, dtype=bool)  # padding too: the selection ranks it
        with _tile_pool(True) as evaluation.pool:
            f, _ = evaluation.evaluate(theta.reshape(-1, 3), every, values_only=True)
        return f.reshape(points, chunk.size)
    every = np.ones(chunk.size, dtype=bool)
    return np.stack([polish.evaluate(point, every, values_only=True)[0] for point in theta])


def refine(
    chunk: Chunk,
    role: str,
    theta: np.ndarray,
    iterations: int,
    tolerance: float | None = None,
    patience: int | None = None,
    tiles: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Projected Gauss-Newton from theta ``(G, P, 3)`` on the ``role`` grid (``tolerance``,
    ``patience``: see :func:`~sostiae_jax.gauss_newton.projected_gauss_newton`; by default
    :data:`REFINE_TOLERANCE` and :data:`REFINE_PATIENCE`); chunks of
    single-lane problems longer than a tile run in tiles (:data:`REFINE_TILE`, and
    :data:`POLISH_TILE` on the reporting grid; ``tiles``: a cache of placed tiles shared with
    the chunk's other evaluations, see :class:`_Tile`).

    Returns ``(theta (G, P, 3), f (G, P), evaluations)``.
    """
    points = theta.shape[0]
    refinement = _Refinement(chunk, role, points, tiles)
    # a chunk's padding problems (copies of its first) are left where they start: in tiles,
    # their lanes are never evaluated
    real = np.tile(np.arange(chunk.size) < len(chunk.items), points) if FREEZE_PADDING else None
    with _tile_pool(refinement.in_tiles) as refinement.pool:
        flat, f, evaluations = projected_gauss_newton(
            refinement.evaluate,
            theta.reshape(-1, 3),
            refinement.lower,
            refinement.upper,
            iterations,
            patience=REFINE_PATIENCE if patience is None else patience,
            tolerance=REFINE_TOLERANCE if tolerance is None else tolerance,
            solve=real,
        )
    return flat.reshape(theta.shape), f.reshape(points, chunk.size), evaluations


def later_warm_ups(chunk: Chunk, options: TuneOptions) -> list[Callable[[], None]]:
    """The warm-ups of the search's stages on the reporting grid (see
    :meth:`sostiae_jax._setup._Program.warm`), in the order the search needs them: the
    ranking's objective (a step per group; none where the polish's program ranks, see
    :func:`polish_ranks`), then the polish's evaluations. Run on another thread while the
    search grid's stages run, their compiles overlap that work (``runner.COMPILE_AHEAD``).
    None for ``method="optax"``."""
    if options.method != "gauss-newton":
        return []
    theta = np.zeros((min(options.refine, options.starts), chunk.size, 3))
    steps: list[Callable[[], None]] = []
    if not polish_ranks(chunk, options):  # (else the polish's program ranks too)
        steps += [
            partial(_warm_objective, batch, blocks[0])
            for batch, blocks in _objective_blocks(chunk, "report", theta)
        ]
    if options.polish_iterations > 0:
        steps.append(partial(_warm_refinement, chunk, "report", 1))
    return steps


def _warm_objective(batch, theta: np.ndarray) -> None:
    objective.warm(batch.arrays, _put(theta), batch.spec)


def _warm_refinement(chunk: Chunk, role: str, points: int) -> None:
    _Refinement(chunk, role, points).warm()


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
    """Per problem, the candidate ``(P, C, 3)`` of least loss ``(P, C)`` among the stable
    ones, whether there was one (else the least-loss candidate), and the picked candidate's
    loss (``inf`` where it is not finite)."""
    stable = stable_candidates(chunk, candidates)
    finite = np.where(np.isfinite(losses), losses, np.inf)
    ranked = np.where(stable, finite, np.inf)
    any_stable = np.isfinite(ranked).any(axis=1)
    pick = np.where(any_stable, ranked.argmin(axis=1), finite.argmin(axis=1))
    rows = np.arange(chunk.size)
    return candidates[rows, pick], any_stable, finite[rows, pick]


def _refine_best(chunk: Chunk, options: TuneOptions, points: np.ndarray, count: int, tiles: dict):
    """Screen ``points (S, P, 3)`` on the search grid, refine the ``count`` best there and
    evaluate them on the reporting grid: ``(refined (count, P, 3), decided (count, P),
    evaluations)``."""
    loss = search_values(chunk, options, points)
    best = np.argsort(loss, axis=0, kind="stable")[:count]
    theta = points[best, np.arange(chunk.size)[None, :]]
    refined, _, evaluations = refine(chunk, "search", theta, options.iterations)
    return refined, report_values(chunk, options, refined, tiles), evaluations


def hop_points(chunk: Chunk, options: TuneOptions, chosen: np.ndarray, round_: int) -> np.ndarray:
    """Round ``round_``'s ``options.starts`` points ``(S, P, 3)`` scattered log-uniformly within
    a factor :data:`HOP_SPREAD` of ``chosen (P, 3)`` (seeded; a gain at zero is lifted to
    :data:`START_LOW` first), clipped to the bounds."""
    floor = np.where(chunk.upper > chunk.lower, START_LOW, 0.0)
    rng = np.random.default_rng([options.seed, round_ + 1])
    spread = np.log(HOP_SPREAD)
    factors = np.exp(rng.uniform(-spread, spread, size=(options.starts, 1, 3)))
    return np.clip(np.maximum(chosen, floor)[None] * factors, chunk.lower, chunk.upper)


def _hop(chunk: Chunk, options: TuneOptions, chosen: np.ndarray, value: np.ndarray, tiles):
    """Rounds of basin hopping around ``chosen (P, 3)`` (reporting-grid objective ``value``;
    ``tiles``: see :func:`refine`)."""
    evaluations = 0
    count = min(options.refine, options.starts)
    for round_ in range(options.hops):
        points = hop_points(chunk, options, chosen, round_)
        refined, decided, spent = _refine_best(chunk, options, points, count, tiles)
        evaluations += spent
        # the candidate is the round's least-loss stable one, if any
        candidate, stable, loss = _select(chunk, refined.transpose(1, 0, 2), decided.T)
        better = stable & (loss < value)
        chosen = np.where(better[:, None], candidate, chosen)
        value = np.where(better, loss, value)
    return chosen, evaluations


def search_chunk(chunk: Chunk, options: TuneOptions) -> SearchOutcome:
    """Screen, refine, rank on the reporting grid, select the best stable, (hop,) polish."""
    if options.method == "optax":
        from .gradient_search import search_chunk_optax

        return search_chunk_optax(chunk, options)
    starts = start_points(options)
    screened = np.clip(starts[:, None, :], chunk.lower[None], chunk.upper[None])  # (S, P, 3)
    screen_loss = search_values(chunk, options, screened)
    refine_count = min(options.refine, starts.shape[0])
    best = np.argsort(screen_loss[1:], axis=0, kind="stable")[: refine_count - 1] + 1
    pick = np.concatenate([np.zeros((1, chunk.size), dtype=int), best], axis=0)  # (R, P)
    theta = screened[pick, np.arange(chunk.size)[None, :]]
    refined, _, evaluations = refine(chunk, "search", theta, options.iterations)
    tiles: dict = {}  # the reporting grid's placed tiles, shared by the ranking and polish
    decided = report_values(chunk, options, refined, tiles)  # (R, P) on the grid that decides
    # value: the chosen point's objective on the reporting grid
    chosen, any_stable, value = _select(chunk, refined.transpose(1, 0, 2), decided.T)
    if not np.all(any_stable):  # fall back on the screened points for those problems
        screened_report = objective_values(chunk, "report", screened)
        fallback, fallback_stable, fallback_value = _select(
            chunk, screened.transpose(1, 0, 2), screened_report.T
        )
        use = ~any_stable & fallback_stable
        chosen = np.where(use[:, None], fallback, chosen)
        value = np.where(use, fallback_value, value)
        any_stable = any_stable | fallback_stable
    if chunk.hard and options.hops > 0:
        value = np.where(any_stable, value, np.inf)
        chosen, spent = _hop(chunk, options, chosen, value, tiles)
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
            tiles,
        )
        evaluations += spent
        keep = stable_candidates(chunk, polished[0][:, None, :])[:, 0] | ~any_stable
        chosen = np.where(keep[:, None], polished[0], chosen)
    return SearchOutcome(chosen, any_stable, evaluations)
