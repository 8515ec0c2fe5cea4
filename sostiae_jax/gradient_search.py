"""The differentiable search: projected optax steps on the normalised gains, with ``jax`` gradients
through the reference simulators, for a custom objective and (``method="optax"``) the built-in
criteria.

``search_chunk_optax`` keeps the strategy of :func:`sostiae_jax.search.search_chunk` around a
different refinement:

1. *screen* the ``starts`` points of :func:`~sostiae_jax.search.start_points` (the built-in
   criteria on the search grid, as the default search does; a custom objective on the reporting
   grid, where it is defined);
2. *optimise* the zero start and the ``refine - 1`` best others by ``steps`` projected
   gradient steps on the reporting grid: each lane's gradient by its own pass through the
   differentiable kernels of :mod:`sostiae_jax.simulate` (``vmap``-ped; never the batch-last
   kernel of :mod:`sostiae_jax.lanes`), reverse mode (``jax.value_and_grad``) without a dead
   time and forward mode (``jax.jvp``, 3 tangents) through the delay line, whichever was
   measured faster (:data:`GRADIENT_MODE`), then the chain rule of a robust problem's mean or
   worst member; the update by the
   ``optax`` transformation ``vmap``-ped over the points, so that a transformation that looks at
   the whole gradient (global-norm clipping, ...) still sees one point's three gains, then
   ``optax.projections.projection_box`` onto the gain bounds. Every point keeps the best value
   it has visited; a non-finite objective or gradient at a point zeroes its gradient and moves
   it half-way back to its best point, so it cannot poison the others;
3. *select* the best candidate whose closed loop is stable (:mod:`sostiae_jax.stability`);
4. *hop* (plants with a right-half-plane pole or zero): the rounds of basin hopping of the
   default search, with step 2 as the refinement.

There is no Gauss-Newton polish: the result is optax's. A custom objective ``fn(t, y, u,
y_target)`` sees one case's arrays on its reporting grid (the kernels' right limits:
``u[0] = u(0+)``, and for ideal PID ``u`` leaves out the derivative's impulse at the step), with
``y`` and ``u`` clipped to ``+-Y_CLIP``. So that it sees exactly that grid, lanes of different
reporting-grid lengths are regrouped into separate sub-batches here (no time padding); the
built-in criteria run on the padded batches as they are. The value of ``fn`` at the returned
gains comes back in :attr:`OptaxOutcome.member_objective` for the report.

The default transformation (:func:`default_optimizer`) is Adam with a cosine-decayed step, chosen
by ``benchmarks/methods.py`` (see ``docs/research.md``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ._setup import jit
from .batching import Chunk
from .case import TuneOptions
from .interrupt import check
from .objective import Y_CLIP, GridArrays, KernelSpec
from .objective import lane_objective as objective_lane
from .search import (
    SearchOutcome,
    _select,
    hop_points,
    objective_values,
    stable_candidates,
    start_points,
)
from .simulate import continuous_response, delay_response, sampled_response

__all__ = [
    "OptaxOutcome",
    "search_chunk_optax",
    "default_optimizer",
    "validate_objective",
    "lane_objective",
    "GRADIENT_MODE",
    "LEARNING_RATE",
    "FINAL_FRACTION",
    "SEGMENT",
]

#: The default optimizer's peak step (normalised gains) and the fraction of it left at the end
#: of the cosine decay (:func:`default_optimizer`; chosen by ``benchmarks/methods.py``).
LEARNING_RATE = 0.2
FINAL_FRACTION = 0.01
#: How each kernel's gradient is taken: ``"reverse"`` (``jax.value_and_grad``) or ``"forward"``
#: (``jax.jvp`` with 3 tangents). Measured on a CPU, 48 lanes x 2048 steps, one value and
#: gradient (``docs/research.md``): no dead time, reverse 22 ms, forward 34 ms (primal 4 ms);
#: dead time, forward 62 ms, reverse 183 ms (primal 25 ms; reverse mode stores the delay line
#: at every step).
GRADIENT_MODE = {"lanes": "reverse", "delay": "forward", "sampled": "forward"}
#: Optax steps per compiled call (a Ctrl-C is seen between calls); the last call masks the steps
#: past ``steps``, so one program serves every ``steps``.
SEGMENT = 50
#: Starts screened per compiled call (the same program for every chunk of a size).
SCREEN_BLOCK = 16
#: Length of the nominal grid :func:`validate_objective` traces a custom objective on.
NOMINAL_SAMPLES = 501


@dataclass
class OptaxOutcome(SearchOutcome):
    """:class:`~sostiae_jax.search.SearchOutcome` plus, for a custom objective, its value at the
    returned gains per (problem, member) ``(P, M)`` (``nan`` where a problem has no such member;
    ``None`` for the built-in criteria, which the report computes)."""

    member_objective: np.ndarray | None = None


@functools.lru_cache(maxsize=16)
def default_optimizer(steps: int) -> optax.GradientTransformation:
    """``optax.adam`` with a step decaying from :data:`LEARNING_RATE` to
    ``FINAL_FRACTION * LEARNING_RATE`` on a cosine over ``steps`` steps.

    Cached per ``steps``: the compiled programs are keyed on the transformation, so one object
    per ``steps`` lets every chunk reuse them.
    """
    schedule = optax.cosine_decay_schedule(LEARNING_RATE, steps, alpha=FINAL_FRACTION)
    return optax.adam(schedule)


def _first_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    line = text[0] if text else ""
    return f"{type(error).__name__}: {line}"[:160]


@functools.lru_cache(maxsize=64)
def _checked(fn: Callable[..., Any], length: int) -> None:
    shape = jax.ShapeDtypeStruct((length,), jnp.float64)
    try:
        out = jax.eval_shape(fn, shape, shape, shape, shape)
    except Exception as error:  # noqa: BLE001 - any failure to trace is the user's function
        raise ValueError(
            f"objective: fn(t, y, u, y_target) cannot be traced by JAX ({_first_line(error)}); "
            "write it with jax.numpy, without float(), if on values or NumPy calls"
        ) from None
    leaves = jax.tree_util.tree_leaves(out)
    if len(leaves) != 1 or not hasattr(leaves[0], "shape") or leaves[0].shape != ():
        described = (
            "nothing"
            if not leaves
            else ", ".join(
                f"{getattr(leaf, 'dtype', type(leaf).__name__)}{list(getattr(leaf, 'shape', []))}"
                for leaf in leaves[:3]
            )
        )
        raise ValueError(
            f"objective: fn(t, y, u, y_target) must return one scalar, got {described}; "
            "reduce it, e.g. jnp.trapezoid(jnp.abs(y_target - y), t)"
        )
    if not jnp.issubdtype(leaves[0].dtype, jnp.floating):
        raise ValueError(
            f"objective: fn(t, y, u, y_target) must return a real floating-point scalar, got "
            f"{leaves[0].dtype}[] (its gradient is needed)"
        )


def validate_objective(fn: Any, length: int = NOMINAL_SAMPLES) -> None:
    """Check a custom objective up front: callable, traceable by JAX on arrays of ``length``
    samples (``jax.eval_shape``, nothing is run) and returning one real scalar. Raises a
    one-line ``ValueError`` naming ``objective``."""
    if not callable(fn):
        raise ValueError(
            f"objective={fn!r:.60}: pass a function fn(t, y, u, y_target) returning a scalar"
        )
    try:
        _checked(fn, int(length))
    except TypeError:  # an unhashable callable: check it without the cache
        _checked.__wrapped__(fn, int(length))


# --- the per-lane objectives (one loop, one point; vmapped by the caller) -----------------------


def _response(lane, gains, exo, spec: KernelSpec):
    """``(y, u)`` of one lane by its differentiable reference kernel."""
    if spec.kind == "lanes":
        return continuous_response(lane, gains, exo, spec.n_steps)
    if spec.kind == "delay":
        return delay_response(lane, gains, exo, spec.n_steps, spec.ring)
    return sampled_response(lane, gains, exo, spec.n_steps, spec.substeps, spec.max_delay)


_SETPOINT = (1.0, 0.0)
_LOAD = (0.0, 1.0)


def _custom_lane(row: GridArrays, theta, spec: KernelSpec, fn):
    gains = theta * row.scale
    y, u = _response(row.lanes, gains, jnp.array(_SETPOINT), spec)
    y = jnp.clip(y, -Y_CLIP, Y_CLIP)
    u = jnp.clip(u, -Y_CLIP, Y_CLIP)
    t = jnp.arange(spec.n_steps + 1) * row.lanes.h
    value = jnp.reshape(jnp.asarray(fn(t, y, u, row.target[: spec.n_steps + 1])), ())
    ok = jnp.all(jnp.isfinite(y)) & jnp.isfinite(value)
    return jnp.where(ok, value, jnp.inf)


def _builtin_lane(row: GridArrays, theta, spec: KernelSpec):
    """The built-in objective of one lane by the reference kernel (the blocks of
    :mod:`sostiae_jax.objective`)."""
    return objective_lane(row, theta, spec)


def lane_objective(row: GridArrays, theta, spec: KernelSpec, fn=None):
    """The objective of one lane (a :class:`~sostiae_jax.objective.GridArrays` row, no lane
    axis) at normalised gains ``theta (3,)``: ``fn`` of its reporting-grid arrays, or the
    built-in criterion when ``fn`` is ``None``; ``inf`` where it is not finite. Differentiable
    (``jax.grad``, ``jax.jvp``) in ``theta`` and in every array of ``row``."""
    if fn is None:
        return _builtin_lane(row, theta, spec)
    return _custom_lane(row, theta, spec, fn)


# --- a chunk's lanes as parts of one compiled objective ----------------------------------------


class _Part(NamedTuple):
    """Lanes of one kernel and grid: a row of ``arrays`` per lane, the problem and member it
    belongs to (``problem == P`` for padding lanes, whose values are dropped)."""

    arrays: GridArrays
    problem: jax.Array
    member: jax.Array


class _Aggregate(NamedTuple):
    """How members combine into a problem's objective: ``weights (P, M)`` of a mean, ``mask
    (P, M)`` of the members that exist, ``maximum (P,)`` for the worst-member problems."""

    weights: jax.Array
    mask: jax.Array
    maximum: jax.Array


class _Plan(NamedTuple):
    """The static side of a chunk's objective (hashable: a jit key)."""

    specs: tuple[KernelSpec, ...]
    fn: Any
    problems: int
    width: int


def _pow2(value: int) -> int:
    return 1 << max(0, (max(1, value) - 1).bit_length())


def _parts(chunk: Chunk, custom: bool) -> tuple[tuple[_Part, ...], tuple[KernelSpec, ...]]:
    """The chunk's reporting-grid lanes as parts: one per group (built-in criteria) or per group
    and exact reporting-grid length (custom objective), each without duplicate lanes and padded
    to a power of two."""
    parts, specs = [], []
    for group in chunk.groups:
        batch = group.report
        seen: dict[tuple[int, int], int] = {}
        for lane, slot in enumerate(group.slots):
            seen.setdefault(slot, lane)
        lanes = sorted(seen.values())
        if custom:
            by_length: dict[int, list[int]] = {}
            for lane in lanes:
                by_length.setdefault(group.members[lane].report.n_steps, []).append(lane)
            subsets = [(batch.spec._replace(n_steps=n), ls) for n, ls in sorted(by_length.items())]
        else:
            subsets = [(batch.spec, lanes)]
        for spec, subset in subsets:
            count = _pow2(len(subset))
            index = np.array(subset + [subset[0]] * (count - len(subset)))
            arrays = jax.tree_util.tree_map(lambda leaf, i=index: leaf[i], batch.arrays)
            problem = np.array([group.slots[i][0] for i in index], dtype=np.int32)
            member = np.array([group.slots[i][1] for i in index], dtype=np.int32)
            problem[len(subset) :] = chunk.size  # padding: dropped
            spec = spec._replace(use_load=spec.use_load and not custom)
            if custom:
                spec = spec._replace(use_u=False, use_freq=False, use_noise=False)
            parts.append(_Part(arrays, jnp.asarray(problem), jnp.asarray(member)))
            specs.append(spec)
    return tuple(parts), tuple(specs)


def _aggregate(chunk: Chunk) -> _Aggregate:
    width = chunk.member_count
    padded = chunk.items + [chunk.items[0]] * (chunk.size - len(chunk.items))
    weights = np.zeros((chunk.size, width))
    mask = np.zeros((chunk.size, width), dtype=bool)
    for p, item in enumerate(padded):
        count = len(item.members)
        weights[p, :count] = item.problem.weights if count > 1 else 1.0
        mask[p, :count] = True
    maximum = np.array([item.problem.aggregate == "max" for item in padded])
    return _Aggregate(jnp.asarray(weights), jnp.asarray(mask), jnp.asarray(maximum))


def _member_values(parts, theta, plan: _Plan):
    """Each member's objective at theta ``(G, P, 3)`` -> ``(G, P, M)`` (0 where none)."""
    points = theta.shape[0]
    values = jnp.zeros((points, plan.problems, plan.width), dtype=theta.dtype)
    for part, spec in zip(parts, plan.specs, strict=True):
        lane_theta = theta[:, jnp.minimum(part.problem, plan.problems - 1)]  # (G, L, 3)
        run = partial(lane_objective, spec=spec, fn=plan.fn)
        lane_values = jax.vmap(jax.vmap(run), in_axes=(None, 0))(part.arrays, lane_theta)
        values = values.at[:, part.problem, part.member].set(lane_values, mode="drop")
    return values


def _combine(values, aggregate: _Aggregate):
    mean = jnp.sum(jnp.where(aggregate.mask, aggregate.weights * values, 0.0), axis=-1)
    worst = jnp.max(jnp.where(aggregate.mask, values, -jnp.inf), axis=-1)
    f = jnp.where(aggregate.maximum, worst, mean)
    return jnp.where(jnp.isfinite(f), f, jnp.inf)


@jit(static_argnames=("plan",))
def _evaluate(parts, aggregate, theta, plan: _Plan):
    """``(problem objective (G, P), member objectives (G, P, M))`` at theta ``(G, P, 3)``."""
    values = _member_values(parts, theta, plan)
    return _combine(values, aggregate), values


def _lane_value_and_grad(run, mode: str):
    """``run(row, theta) -> value`` -> ``(value, d value / d theta (3,))`` of one lane."""
    if mode == "reverse":
        return jax.value_and_grad(run, argnums=1)

    def forward(row, theta):
        def along(tangent):
            return jax.jvp(lambda th: run(row, th), (theta,), (tangent,))

        value, slopes = jax.vmap(along, out_axes=(None, 0))(jnp.eye(3, dtype=theta.dtype))
        return value, slopes

    return forward


def _value_and_grad(parts, aggregate, theta, plan: _Plan, modes: tuple[str, ...]):
    """The objective ``(G, P)``, the members' objectives ``(G, P, M)`` and the gradient
    ``(G, P, 3)`` at theta ``(G, P, 3)``: each lane's gradient by its own pass (``modes``, one
    per part), then the chain rule of the mean or the worst member."""
    points = theta.shape[0]
    values = jnp.zeros((points, plan.problems, plan.width), dtype=theta.dtype)
    grads = jnp.zeros((points, plan.problems, plan.width, 3), dtype=theta.dtype)
    for part, spec, mode in zip(parts, plan.specs, modes, strict=True):
        lane_theta = theta[:, jnp.minimum(part.problem, plan.problems - 1)]  # (G, L, 3)
        run = _lane_value_and_grad(partial(lane_objective, spec=spec, fn=plan.fn), mode)
        lane_values, lane_grads = jax.vmap(jax.vmap(run), in_axes=(None, 0))(
            part.arrays, lane_theta
        )
        values = values.at[:, part.problem, part.member].set(lane_values, mode="drop")
        grads = grads.at[:, part.problem, part.member].set(lane_grads, mode="drop")
    f = _combine(values, aggregate)
    worst = jnp.argmax(jnp.where(aggregate.mask, values, -jnp.inf), axis=-1)  # (G, P)
    worst_grad = jnp.take_along_axis(grads, worst[..., None, None], axis=2)[:, :, 0]
    mean_grad = jnp.sum(
        jnp.where(aggregate.mask[..., None], aggregate.weights[..., None] * grads, 0.0), axis=2
    )
    grad = jnp.where(aggregate.maximum[None, :, None], worst_grad, mean_grad)
    return f, values, grad


class _State(NamedTuple):
    theta: jax.Array  # (G, P, 3)
    opt: Any  # the optimizer's state, a leading axis of G * P
    best_theta: jax.Array
    best_f: jax.Array  # (G, P)
    best_members: jax.Array  # (G, P, M)
    step: jax.Array  # () int


@jit(static_argnames=("plan", "optimizer", "length", "modes"))
def _segment(parts, aggregate, state: _State, lower, upper, steps, plan, optimizer, length, modes):
    """``length`` projected optax steps (those past ``steps`` leave the state as it is)."""
    shape = state.theta.shape

    def body(state: _State, _):
        f, members, grad = _value_and_grad(parts, aggregate, state.theta, plan, modes)
        active = state.step < steps
        finite = jnp.isfinite(f)
        better = active & finite & (f < state.best_f)
        best_theta = jnp.where(better[..., None], state.theta, state.best_theta)
        best_f = jnp.where(better, f, state.best_f)
        best_members = jnp.where(better[..., None], members, state.best_members)
        grad = jnp.where(finite[..., None] & jnp.isfinite(grad), grad, 0.0)
        flat = state.theta.reshape(-1, 3)
        updates, opt = jax.vmap(optimizer.update)(grad.reshape(-1, 3), state.opt, flat)
        moved = optax.projections.projection_box(
            optax.apply_updates(flat, updates), lower.reshape(-1, 3), upper.reshape(-1, 3)
        ).reshape(shape)
        back = 0.5 * (state.theta + best_theta)  # from a non-finite point towards the best one
        theta = jnp.where(finite[..., None], moved, back)

        def keep(new, old):
            return jnp.where(active, new, old)

        new = _State(
            keep(theta, state.theta),
            jax.tree_util.tree_map(keep, opt, state.opt),
            best_theta,
            best_f,
            best_members,
            state.step + 1,
        )
        return new, None

    state, _ = jax.lax.scan(body, state, None, length=length)
    return state


@dataclass
class _Search:
    """One chunk's objective (its parts, aggregation and static plan) and every candidate it
    has evaluated on the reporting grid (``pool``: theta, objective, members' objectives)."""

    chunk: Chunk
    options: TuneOptions
    parts: tuple[_Part, ...]
    aggregate: _Aggregate
    plan: _Plan
    custom: bool
    evaluations: int = 0
    pool: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

    def _remember(self, theta, f, members):
        self.pool.append((np.asarray(theta), np.asarray(f), np.asarray(members)))

    def screen(self, points: np.ndarray) -> np.ndarray:
        """The objective at ``points (S, P, 3)``: a custom one on the reporting grid (in blocks
        of :data:`SCREEN_BLOCK` starts), the built-in ones on the search grid (as the default
        search screens)."""
        self.evaluations += points.shape[0]
        if not self.custom:
            return objective_values(self.chunk, "search", points)
        values = []
        for begin in range(0, points.shape[0], SCREEN_BLOCK):
            block = points[begin : begin + SCREEN_BLOCK]
            padded = np.concatenate([block, np.repeat(block[:1], SCREEN_BLOCK - len(block), 0)])
            check()
            f, members = _evaluate(self.parts, self.aggregate, jnp.asarray(padded), self.plan)
            count = len(block)
            self._remember(block, np.asarray(f)[:count], np.asarray(members)[:count])
            values.append(np.asarray(f)[:count])
        return np.concatenate(values)

    def optimise(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Projected optax steps from theta ``(G, P, 3)``: the best of the ``steps`` points
        each start visited, ``(theta (G, P, 3), f (G, P))``."""
        chunk, options = self.chunk, self.options
        optimizer = options.optimizer or default_optimizer(options.steps)
        points = theta.shape[0]
        self.evaluations += points * options.steps
        lower = jnp.asarray(np.broadcast_to(chunk.lower[None], theta.shape))
        upper = jnp.asarray(np.broadcast_to(chunk.upper[None], theta.shape))
        start = optax.projections.projection_box(jnp.asarray(theta), lower, upper)
        state = _State(
            start,
            jax.vmap(optimizer.init)(start.reshape(-1, 3)),
            start,
            jnp.full((points, chunk.size), jnp.inf, dtype=start.dtype),
            jnp.zeros((points, chunk.size, chunk.member_count), dtype=start.dtype),
            jnp.zeros((), dtype=jnp.int32),
        )
        length = min(SEGMENT, options.steps)
        for _ in range(-(-options.steps // length)):
            check()
            state = _segment(
                self.parts,
                self.aggregate,
                state,
                lower,
                upper,
                options.steps,
                plan=self.plan,
                optimizer=optimizer,
                length=length,
                modes=tuple(GRADIENT_MODE[spec.kind] for spec in self.plan.specs),
            )
        best = np.asarray(state.best_theta)
        self._remember(best, state.best_f, state.best_members)
        return best, np.asarray(state.best_f)

    def refine_best(self, points: np.ndarray, count: int, keep_first: bool):
        """Screen ``points (S, P, 3)`` and optimise the ``count`` best (the first always, with
        ``keep_first``): ``(theta (count, P, 3), f (count, P), screened (S, P))``."""
        loss = self.screen(points)
        if keep_first:
            best = np.argsort(loss[1:], axis=0, kind="stable")[: count - 1] + 1
            pick = np.concatenate([np.zeros((1, self.chunk.size), dtype=int), best], axis=0)
        else:
            pick = np.argsort(loss, axis=0, kind="stable")[:count]
        theta = points[pick, np.arange(self.chunk.size)[None, :]]
        refined, f = self.optimise(theta)
        return refined, f, loss

    def lookup(self, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The objective ``(P,)`` and the members' objectives ``(P, M)`` of ``chosen (P, 3)``,
        from the candidates evaluated so far (the last match; ``inf``/``nan`` if none)."""
        size, width = self.chunk.size, self.chunk.member_count
        f = np.full(size, np.inf)
        members = np.full((size, width), np.nan)
        for theta, values, member_values in self.pool:
            match = np.all(theta == chosen[None], axis=-1)  # (G, P)
            for g, p in zip(*np.nonzero(match), strict=True):
                f[p], members[p] = values[g, p], member_values[g, p]
        return f, members


def _search(chunk: Chunk, options: TuneOptions) -> _Search:
    custom = options.objective is not None
    parts, specs = _parts(chunk, custom)
    if custom:
        for spec in sorted({s.n_steps for s in specs}):
            validate_objective(options.objective, spec + 1)
    plan = _Plan(specs, options.objective, chunk.size, chunk.member_count)
    return _Search(chunk, options, parts, _aggregate(chunk), plan, custom)


def _hop(search: _Search, chosen: np.ndarray, value: np.ndarray) -> np.ndarray:
    """The default search's basin hopping around ``chosen (P, 3)``, refined by optax."""
    chunk, options = search.chunk, search.options
    count = min(options.refine, options.starts)
    for round_ in range(options.hops):
        points = hop_points(chunk, options, chosen, round_)
        refined, decided, _ = search.refine_best(points, count, keep_first=False)
        candidates = refined.transpose(1, 0, 2)
        # the candidate is the round's least-loss stable one, if any
        candidate, stable, loss = _select(chunk, candidates, decided.T)
        better = stable & (loss < value)
        chosen = np.where(better[:, None], candidate, chosen)
        value = np.where(better, loss, value)
    return chosen


def search_chunk_optax(chunk: Chunk, options: TuneOptions) -> OptaxOutcome:
    """Screen, optimise by projected optax steps, select the best stable, (hop); see the module
    docstring. Raises a one-line ``ValueError`` if a custom objective cannot be traced."""
    search = _search(chunk, options)
    starts = start_points(options)
    screened = np.clip(starts[:, None, :], chunk.lower[None], chunk.upper[None])  # (S, P, 3)
    count = min(options.refine, starts.shape[0])
    refined, decided, screen_loss = search.refine_best(screened, count, keep_first=True)
    chosen, any_stable, value = _select(chunk, refined.transpose(1, 0, 2), decided.T)
    if not np.all(any_stable):  # fall back on the screened points for those problems
        # a custom objective was screened on the reporting grid already
        report = screen_loss if search.custom else objective_values(chunk, "report", screened)
        fallback, fallback_stable, fallback_value = _select(
            chunk, screened.transpose(1, 0, 2), report.T
        )
        use = ~any_stable & fallback_stable
        chosen = np.where(use[:, None], fallback, chosen)
        value = np.where(use, fallback_value, value)
        any_stable = any_stable | fallback_stable
    if chunk.hard and options.hops > 0:
        if search.custom:
            value = search.lookup(chosen)[0]
        value = np.where(any_stable, value, np.inf)
        chosen = _hop(search, chosen, value)
        any_stable = any_stable | stable_candidates(chunk, chosen[:, None, :])[:, 0]
    members = search.lookup(chosen)[1] if search.custom else None
    return OptaxOutcome(chosen, any_stable, search.evaluations, members)
