"""The search objective on a batch of lanes, and its linearisation by forward differences.

A call takes normalised gains ``theta (G, L, 3)``: ``G`` points for each of the ``L`` lanes of a
:class:`GridArrays` batch (``Kp = theta_0 kappa``, ``Ki = theta_1 kappa/Ts``, ``Kd = theta_2
kappa Ts``, see :func:`sostiae_jax.case.gain_scale`), and runs all ``G L`` closed loops as one
batch (point-major, so that per-lane arrays broadcast over points).

The objective of a lane is a sum of residual blocks, each ``sum w |r|^p``:

==============  ====================================================  =====  =================
block           residual r                                            p      weights w
==============  ====================================================  =====  =================
criterion       ``e = target - y`` after the setpoint step (eq. 4)     1 / 2  trapezoid (x t)
load            ``y`` after a unit load step at the plant input        1      load weight x trap.
``u_max``       ``relu(|u|/u_max - 1)`` after the setpoint step        2      penalty x trap.
``ms_max``      ``relu(|S(jw)| - ms_max)`` on the penalty frequencies  2      penalty
``mt_max``      ``relu(|T(jw)| - mt_max)``                             2      penalty
``noise_max``   ``relu(|C(inf)|/noise_max - 1)``                       2      penalty
==============  ====================================================  =====  =================

IAE and ITAE have ``p = 1`` (ITAE with ``t`` in the weights), ISE ``p = 2``. Which blocks exist
is static (:class:`KernelSpec`), so a call without the new options compiles and costs what the
paper's objective alone does. :func:`linearise` returns the objective and its forward-difference
gradient (the primal and three shifted points in one pass) with the residuals and their
Jacobian on each lane's model samples (every ``stride``-th sample of *its own* grid, so that a
lane's model does not depend on the other lanes of its batch), which
:mod:`sostiae_jax.gauss_newton` turns into a step. On the reporting grid of a loop without dead
time the model's four points are simulated on the model samples alone (a grid of ``stride``
times longer steps, exact for a step input) and only the primal on the full grid: the polish's
linearisation costs about half the steps. Non-finite points get ``f = inf``;
unstable trial points are clipped, never raised.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ._setup import jit
from .controller import continuous_law, frequency_response, high_frequency_gain, sampled_law
from .lanes import continuous_response_lanes, delay_response_lanes
from .simulate import LaneArrays, continuous_response, delay_response, sampled_response

__all__ = [
    "KernelSpec",
    "GridArrays",
    "Linearisation",
    "objective",
    "lane_objective",
    "linearise",
    "linearisation",
    "linearisation_values",
    "shifted_points",
    "primal_objective",
    "model_weights",
    "block_names",
    "responses",
    "simulate_runs",
    "FD_STEP",
    "Y_CLIP",
    "MODEL_DTYPE",
]

#: Responses are clipped to +-Y_CLIP inside the objective so that it stays finite.
Y_CLIP = 1e6
#: Relative step of the forward differences: ``theta_i + FD_STEP max(1, |theta_i|)``.
FD_STEP = 1e-7
#: Precision of the Gauss-Newton model's arrays (the objective itself is always float64).
MODEL_DTYPE = np.float32


class KernelSpec(NamedTuple):
    """What a compiled program simulates (all static).

    ``kind``: ``"lanes"`` (no dead time, batch-last kernel), ``"delay"`` or ``"sampled"``;
    ``n_steps``: grid length; ``ring``: delay-line length (delay kernel); ``block``: steps per
    block of the batch-last delay kernel (:func:`sostiae_jax.lanes.delay_block`; 0: the
    reference kernel, ``vmap``-ped); ``substeps`` and
    ``max_delay``: steps per period and the longest dead time in periods (sampled kernel);
    ``use_load``, ``use_u``, ``use_freq``, ``use_noise``: which optional blocks exist;
    ``reference``: simulate by the reference kernels (differentiable by ``jax.grad``) instead of
    the batch-last ones; ``model_steps``: if not 0, :func:`linearise`
    simulates the Gauss-Newton model's points on a grid of that many steps of ``stride`` grid
    steps each (see :func:`linearise`).
    """

    kind: str
    n_steps: int
    ring: int = 0
    substeps: int = 0
    max_delay: int = 0
    use_load: bool = False
    use_u: bool = False
    use_freq: bool = False
    use_noise: bool = False
    reference: bool = False
    model_steps: int = 0
    block: int = 0


class GridArrays(NamedTuple):
    """One padded batch of ``L`` lanes on one grid (leading axis ``L`` everywhere).

    ``target``, ``weights`` (the criterion's: trapezoid, times ``t`` for ITAE), ``trapezoid``:
    ``(L, N+1)``, zero past a lane's horizon; ``quadratic`` ``(L,)``: 1 for ISE;
    ``load_weight`` ``(L,)``; ``u_limit``, ``ms_max``, ``mt_max``, ``noise_max`` ``(L,)``: 0
    where there is no limit; ``penalty`` ``(L,)``: the penalties' weight; ``points``
    ``(L, K)``: ``jw`` (continuous) or ``e^{jwh}`` (sampled) on the penalty frequencies,
    ``plant_response`` ``(L, K)`` the plant's frequency response there (dead time included);
    ``scale`` ``(L, 3)``: gains = theta * scale; ``model_index`` ``(L, n)``: the samples of the
    time blocks that the Gauss-Newton model keeps, every ``model_stride`` ``(L,)``-th.
    """

    lanes: LaneArrays
    target: jax.Array
    weights: jax.Array
    trapezoid: jax.Array
    quadratic: jax.Array
    load_weight: jax.Array
    u_limit: jax.Array
    ms_max: jax.Array
    mt_max: jax.Array
    noise_max: jax.Array
    penalty: jax.Array
    points: jax.Array
    plant_response: jax.Array
    scale: jax.Array
    model_index: jax.Array
    model_stride: jax.Array


def _tile(tree, count: int):
    return jax.tree_util.tree_map(
        lambda leaf: jnp.tile(leaf, (count,) + (1,) * (leaf.ndim - 1)), tree
    )


def responses(lanes: LaneArrays, gains, exo, spec: KernelSpec, with_u: bool):
    """``(y (N+1, M), u (N+1, M) or None, ok (M,))`` of ``M`` lanes by the kernel of ``spec``."""
    if spec.kind == "lanes" and not spec.reference:
        return continuous_response_lanes(lanes, gains, exo, spec.n_steps, with_u)
    if spec.kind == "delay" and spec.block and not spec.reference:
        return delay_response_lanes(lanes, gains, exo, spec.n_steps, spec.ring, spec.block, with_u)
    if spec.kind == "lanes":
        run = partial(continuous_response, n_steps=spec.n_steps)
    elif spec.kind == "delay":
        run = partial(delay_response, n_steps=spec.n_steps, ring=spec.ring)
    else:
        run = partial(
            sampled_response,
            n_steps=spec.n_steps,
            substeps=spec.substeps,
            max_delay=spec.max_delay,
        )
    y, u = jax.vmap(run)(lanes, gains, exo)
    return y.T, (u.T if with_u else None), jnp.ones(gains.shape[0], dtype=bool)


def _law(lanes: LaneArrays, gains, sampled: bool):
    if sampled:
        return sampled_law(
            gains, lanes.ideal, lanes.filtered, lanes.tf, lanes.period, lanes.b, lanes.c, xp=jnp
        )
    return continuous_law(gains, lanes.ideal, lanes.filtered, lanes.tf, lanes.b, lanes.c, xp=jnp)


#: Blocks whose rows are time samples (the Gauss-Newton model keeps ``model_index`` rows).
TIME_BLOCKS = ("criterion", "load", "u")


def block_names(spec: KernelSpec) -> tuple[str, ...]:
    """The residual blocks of a program, in order (static)."""
    optional = (
        ("load", spec.use_load),
        ("u", spec.use_u),
        ("frequency", spec.use_freq),
        ("noise", spec.use_noise),
    )
    return ("criterion",) + tuple(name for name, used in optional if used)


def _blocks(arrays: GridArrays, theta, spec: KernelSpec):
    """Residual blocks at theta ``(G, L, 3)``: ``{name: r (n, G, L)}`` and ``ok (G, L)``."""
    groups, count = theta.shape[:2]
    lanes = _tile(arrays.lanes, groups)
    gains = (theta * arrays.scale[None]).reshape(groups * count, 3)
    setpoint = jnp.broadcast_to(jnp.array([1.0, 0.0]), (groups * count, 2))
    if spec.use_load:
        run_lanes, run_gains = _tile(lanes, 2), jnp.concatenate([gains, gains])
        exo = jnp.concatenate([setpoint, setpoint[:, ::-1]])
    else:
        run_lanes, run_gains, exo = lanes, gains, setpoint
    y, u, ok = responses(run_lanes, run_gains, exo, spec, spec.use_u)
    y = jnp.clip(y, -Y_CLIP, Y_CLIP)
    steps, lane_count = spec.n_steps + 1, groups * count
    y_setpoint = y[:, :lane_count].reshape(steps, groups, count)
    ok = ok[:lane_count].reshape(groups, count) & jnp.all(jnp.isfinite(y_setpoint), axis=0)
    blocks = {"criterion": arrays.target.T[:, None, :] - y_setpoint}
    if spec.use_load:
        y_load = y[:, lane_count:].reshape(steps, groups, count)
        ok = ok & jnp.all(jnp.isfinite(y_load), axis=0)
        blocks["load"] = y_load
    if spec.use_u:
        u_setpoint = jnp.clip(u[:, :lane_count], -Y_CLIP, Y_CLIP).reshape(steps, groups, count)
        limit = jnp.where(arrays.u_limit > 0, arrays.u_limit, 1.0)
        excess = jnp.maximum(jnp.abs(u_setpoint) / limit - 1.0, 0.0)
        blocks["u"] = jnp.where(arrays.u_limit > 0, excess, 0.0)
    if spec.use_freq or spec.use_noise:
        law = _law(lanes, gains, spec.kind == "sampled")
    if spec.use_freq:
        controller, _ = frequency_response(law, jnp.tile(arrays.points, (groups, 1)), xp=jnp)
        loop = controller * jnp.tile(arrays.plant_response, (groups, 1))
        sensitivity = 1.0 / (1.0 + loop)
        shaped = []
        for limit, value in ((arrays.ms_max, sensitivity), (arrays.mt_max, loop * sensitivity)):
            limit = jnp.tile(limit, groups)[:, None]
            excess = jnp.maximum(jnp.abs(value) - limit, 0.0)
            shaped.append(jnp.where((limit > 0) & jnp.isfinite(excess), excess, 0.0))
        blocks["frequency"] = jnp.concatenate(shaped, axis=1).T.reshape(-1, groups, count)
    if spec.use_noise:
        gain = high_frequency_gain(law, spec.kind == "sampled", xp=jnp)
        limit = jnp.tile(arrays.noise_max, groups)
        excess = jnp.maximum(gain / jnp.where(limit > 0, limit, 1.0) - 1.0, 0.0)
        blocks["noise"] = jnp.where(limit > 0, excess, 0.0).reshape(1, groups, count)
    return blocks, ok


def block_weights(arrays: GridArrays, spec: KernelSpec, xp=jnp):
    """``{name: (weights (n, L), quadratic (n, L))}`` for the blocks of :func:`_blocks`
    (``xp=numpy`` for host arrays)."""
    trapezoid = arrays.trapezoid.T
    items = {
        "criterion": (
            arrays.weights.T,
            xp.broadcast_to(arrays.quadratic[None] > 0, trapezoid.shape),
        )
    }
    if spec.use_load:
        items["load"] = (arrays.load_weight[None] * trapezoid, xp.zeros(trapezoid.shape, bool))
    if spec.use_u:
        items["u"] = (arrays.penalty[None] * trapezoid, xp.ones(trapezoid.shape, bool))
    if spec.use_freq:
        shape = (2 * arrays.points.shape[1], arrays.penalty.shape[0])
        items["frequency"] = (xp.broadcast_to(arrays.penalty[None], shape), xp.ones(shape, bool))
    if spec.use_noise:
        items["noise"] = (arrays.penalty[None], xp.ones((1, arrays.penalty.shape[0]), bool))
    return items


def _total(blocks, items, ok):
    f = 0.0
    for name, residual in blocks.items():
        weights, quadratic = items[name]
        magnitude = jnp.abs(residual)
        power = jnp.where(quadratic[:, None, :], magnitude * magnitude, magnitude)
        f = f + jnp.sum(weights[:, None, :] * power, axis=0)
    return jnp.where(ok & jnp.isfinite(f), f, jnp.inf)


def lane_objective(row: GridArrays, theta, spec: KernelSpec):
    """The objective of one lane (a :class:`GridArrays` row without the lane axis) at theta
    ``(3,)``, by the reference kernels: differentiable (``jax.grad``, ``jax.jvp``) in theta and
    in every array of ``row``. The research path (:mod:`sostiae_jax.gradient_search`) uses it."""
    arrays = jax.tree_util.tree_map(lambda leaf: leaf[None], row)
    spec = spec._replace(reference=True)
    blocks, ok = _blocks(arrays, theta[None, None], spec)
    return _total(blocks, block_weights(arrays, spec), ok)[0, 0]


@jit(static_argnames=("spec",))
def objective(arrays: GridArrays, theta, spec: KernelSpec):
    """The objective at theta ``(G, L, 3)`` -> ``(G, L)``; ``inf`` where it is not finite."""
    return primal_objective(arrays, theta, spec)


class Linearisation(NamedTuple):
    """The objective at ``G x L`` points and its linearisation (see :func:`linearise`).

    ``f (G, L)``, ``g (G, L, 3)`` its forward-difference gradient, ``r (n, G, L)`` the residuals
    on the model samples and ``jac (3, n, G, L)`` their derivatives ``dr/dtheta``.
    """

    f: jax.Array
    g: jax.Array
    r: jax.Array
    jac: jax.Array


def _model_valid(index):
    """``(L, n)``: which model rows are a lane's own samples (the rest pad it, index 0)."""
    return (jnp.arange(index.shape[1])[None, :] == 0) | (index > 0)


def _model_grid(arrays: GridArrays, spec: KernelSpec) -> tuple[GridArrays, KernelSpec]:
    """The batch on its model grid: each lane's step ``model_stride`` times longer, so that
    sample ``i`` falls on model sample ``i stride`` of the reporting grid (exact: the loop's
    zero-order-hold recursion is exact for a step at any step length); targets and weights
    are those samples' (weights times the stride, zero past a lane's last model sample)."""
    index = arrays.model_index
    scale = jnp.where(_model_valid(index), arrays.model_stride[:, None], 0.0)

    def at_samples(rows):
        return jnp.take_along_axis(rows, index, axis=1)

    lanes = arrays.lanes._replace(h=arrays.lanes.h * arrays.model_stride)
    model = arrays._replace(
        lanes=lanes,
        target=at_samples(arrays.target),
        weights=at_samples(arrays.weights) * scale,
        trapezoid=at_samples(arrays.trapezoid) * scale,
    )
    return model, spec._replace(n_steps=spec.model_steps, model_steps=0)


@jit(static_argnames=("spec",))
def linearise(arrays: GridArrays, theta, spec: KernelSpec):
    """The objective at theta ``(G, L, 3)`` with what a Gauss-Newton step needs.

    The Jacobian comes from forward differences (the primal and three shifted points in one
    pass). Time blocks enter the model on the samples ``model_index``: the model may be
    coarse, ``f`` is exact. With ``spec.model_steps`` (the reporting grid of loops without
    dead time) the four points of the model are simulated on the model grid itself
    (:func:`_model_grid`, a fraction of the steps) and the primal once more on the full grid
    for ``f`` (:func:`primal_objective`), and ``g`` is the forward-difference gradient of the
    model's objective; else ``g`` is that of ``f`` and the model's rows are taken from the
    full responses.
    """
    return linearisation(arrays, theta, spec)


def primal_objective(arrays: GridArrays, theta, spec: KernelSpec):
    """:func:`objective`'s value unjitted, for use inside a program (``(G, L)``)."""
    blocks, ok = _blocks(arrays, theta, spec)
    return _total(blocks, block_weights(arrays, spec), ok)


def linearisation(arrays: GridArrays, theta, spec: KernelSpec, f=None):
    """:func:`linearise` unjitted, for use inside a program; with ``spec.model_steps``,
    ``f (G, L)`` may be the objective at theta (:func:`primal_objective`), which this then
    does not compute again."""
    return linearisation_values(arrays, theta, spec, f)[0]


def fd_steps(theta, xp=jnp):
    """The forward differences' step per gain, ``FD_STEP max(1, |theta_i|)``."""
    return FD_STEP * xp.maximum(1.0, xp.abs(theta))


def shifted_points(theta):
    """The three points ``(3, G, L, 3)`` of the forward differences at theta ``(G, L, 3)``:
    ``theta + FD_STEP max(1, |theta_i|) e_i`` (NumPy or JAX arrays; the same values either
    way: one product by 1 or 0 and one sum per entry)."""
    xp = jnp if isinstance(theta, jax.Array) else np
    step = fd_steps(theta, xp)
    eye = xp.eye(3, dtype=theta.dtype)
    return xp.stack([theta + step * eye[i] for i in range(3)])


def linearisation_values(arrays: GridArrays, theta, spec: KernelSpec, f=None, shifted=None):
    """``(lin, values)``: :func:`linearisation`, and the objective at each of the four points
    it simulates, ``values (4, G, L)`` (on the model grid where ``spec.model_steps``). The
    three shifted points are :func:`shifted_points` of theta, or ``shifted (3, G, L, 3)``
    where given (then ``lin`` is only meaningful if they are those points: the search's
    screen passes others and reads ``values`` alone)."""
    groups, count = theta.shape[:2]
    if spec.model_steps and f is None:
        f = primal_objective(arrays, theta, spec)
    step = fd_steps(theta)
    if shifted is None:
        shifted = shifted_points(theta)
    points = jnp.concatenate([theta[None], shifted]).reshape(4 * groups, count, 3)
    inv_step = 1.0 / jnp.moveaxis(step, -1, 0)  # (3, G, L)
    if spec.model_steps:
        model_arrays, model_spec = _model_grid(arrays, spec)
        blocks, ok = _blocks(model_arrays, points, model_spec)
        values = _total(blocks, block_weights(model_arrays, model_spec), ok)
        values = values.reshape(4, groups, count)
        # past a lane's last model sample its model grid runs on past the horizon: those rows
        # are zero, as on the full grid (the segment model would see their sign changes)
        valid = _model_valid(arrays.model_index).T[:, None, :]
        residual = jnp.concatenate(
            [jnp.where(valid, b, 0.0) if name in TIME_BLOCKS else b for name, b in blocks.items()]
        ).reshape(-1, 4, groups, count)
    else:
        blocks, ok = _blocks(arrays, points, spec)
        values = _total(blocks, block_weights(arrays, spec), ok).reshape(4, groups, count)
        f = values[0]
        index = arrays.model_index.T[:, None, :]  # (n, 1, L), the same for every point

        def model(name):
            block = blocks[name]
            if name not in TIME_BLOCKS:
                return block
            return jnp.take_along_axis(
                block, jnp.broadcast_to(index, index.shape[:1] + block.shape[1:]), axis=0
            )

        residual = jnp.concatenate([model(name) for name in blocks]).reshape(-1, 4, groups, count)
    grads = jnp.stack([(values[i + 1] - values[0]) * inv_step[i] for i in range(3)], -1)
    r0 = residual[:, 0]
    jac = jnp.stack([(residual[:, i + 1] - r0) * inv_step[i] for i in range(3)])
    bad = ~jnp.isfinite(f) | ~jnp.all(jnp.isfinite(grads), axis=-1)
    lin = Linearisation(
        jnp.where(bad, jnp.inf, f), grads, r0.astype(MODEL_DTYPE), jac.astype(MODEL_DTYPE)
    )
    return lin, values


def model_samples(counts, samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Each lane's model samples: every ``stride``-th of its own ``count`` grid samples, with
    ``stride = max(1, count // samples)``. Returns ``(index (L, n), stride (L,))``, padded with
    index 0 (weight 0 in :func:`model_weights`)."""
    counts = np.asarray(counts)
    strides = np.maximum(1, counts // samples)
    lengths = -(-counts // strides)
    index = np.zeros((counts.size, int(lengths.max())), dtype=np.int32)
    for lane, (stride, length) in enumerate(zip(strides, lengths, strict=True)):
        index[lane, :length] = np.arange(length) * stride
    return index, strides


def model_weights(arrays: GridArrays, spec: KernelSpec, strides: np.ndarray, lengths: np.ndarray):
    """``(weights (n, L), quadratic (n, L))`` on the model rows of :func:`linearise` (NumPy):
    the time blocks' weights at each lane's model samples, scaled by its stride."""
    arrays = jax.tree_util.tree_map(np.asarray, arrays)
    index = arrays.model_index  # (L, n)
    valid = np.arange(index.shape[1])[None, :] < np.asarray(lengths)[:, None]
    weights, quadratic = [], []
    for name, (w, q) in block_weights(arrays, spec, xp=np).items():
        w, q = np.asarray(w), np.asarray(q)
        if name in TIME_BLOCKS:
            lanes = np.arange(index.shape[0])[:, None]
            w = (w.T[lanes, index] * strides[:, None] * valid).T
            q = q.T[lanes, index].T
        weights.append(w)
        quadratic.append(q)
    return np.concatenate(weights).astype(MODEL_DTYPE), np.concatenate(quadratic)


@jit(static_argnames=("spec",))
def simulate_runs(arrays: GridArrays, gains, spec: KernelSpec):
    """The responses every result reports, for absolute gains ``(L, 3)``: ``y`` and ``u`` after
    the setpoint step and ``y`` after the load step, each ``(N+1, L)``."""
    count = gains.shape[0]
    lanes = _tile(arrays.lanes, 2)
    setpoint = jnp.broadcast_to(jnp.array([1.0, 0.0]), (count, 2))
    exo = jnp.concatenate([setpoint, setpoint[:, ::-1]])
    y, u, _ = responses(lanes, jnp.concatenate([gains, gains]), exo, spec, True)
    return y[:, :count], u[:, :count], y[:, count:]
