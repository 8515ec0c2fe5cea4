"""The differentiable closed loop (sostiae_jax.differentiable): the companion realisation against
python-control, the fractional delay line against the whole-step kernel and against itself on an
aligned finer grid, and gradients in the gains, the coefficients and the named parameters of an
expression, dead time included, against central finite differences."""

import functools

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference import closed_loops, rk4_delay_response

import sostiae_jax as sj
from sostiae_jax import differentiable as dj
from sostiae_jax.controller import structure_flags
from sostiae_jax.simulate import LaneArrays, delay_response

H = 0.01
T = np.arange(1001) * H  # 10 s
TARGET = sj.target_response(T, 2.5, 1.0)
GAINS = np.array([2.0, 1.0, 0.6])
EXPRESSION = sj.parse_expression("k*exp(-L*s)/(T*s+1)^2", ["k", "T", "L"])
VALUES = {"k": 1.0, "T": 1.0, "L": 0.2345}  # L is 23.45 grid steps


def test_companion_response_matches_python_control():
    num, den = [0.5, 1.0], [1.0, 3.0, 3.0, 1.0]
    y, u = jax.jit(lambda g: dj.step_response(num, den, g, T, structure="PIDF", tf=0.1))(GAINS)
    setpoint_y, setpoint_u, _ = closed_loops(num, den, GAINS, "PIDF", 0.1)
    np.testing.assert_allclose(y, control.step_response(setpoint_y, T).outputs, atol=1e-9)
    np.testing.assert_allclose(u, control.step_response(setpoint_u, T).outputs, atol=1e-8)


def _lane(num, den, structure, delay_steps):
    ideal, filtered = structure_flags(structure)
    return LaneArrays(
        dj.companion(num, den),
        jnp.asarray(ideal),
        jnp.asarray(filtered),
        jnp.asarray(0.1),
        jnp.asarray(1.0),
        jnp.asarray(1.0),
        jnp.asarray(H),
        jnp.asarray(delay_steps),
        jnp.asarray(0.0),
    )


@pytest.mark.parametrize("structure", ["PI", "PIDF", "PID"])
def test_fractional_delay_at_whole_steps_is_the_whole_step_kernel(structure):
    num, den = [1.0], [1.0, 2.0, 1.0]
    gains = GAINS * (np.array([1.0, 1.0, 0.0]) if structure == "PI" else 1.0)
    exo = jnp.array([1.0, 0.0])
    one = _lane(num, den, structure, 30)
    expected = delay_response(one, jnp.asarray(gains), exo, 1000, 64)
    ours = dj.fractional_delay_response(one, jnp.asarray(gains), exo, 1000, 64, 30 * H)
    for a, b in zip(ours, expected, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-13)


def test_fractional_delay_is_second_order_between_steps():
    # L = 25.5 steps on h; on h/2 the same L is 51 whole steps (the exact-delay kernel there)
    num, den, delay = [1.0], [1.0, 2.0, 1.0], 0.255
    y, _ = dj.step_response(num, den, GAINS, T, structure="PI", delay=delay)
    fine = np.arange(2001) * H / 2
    y_fine, _ = dj.step_response(num, den, GAINS, fine, structure="PI", delay=delay)
    # and the whole-step kernel's own error on h at a whole-step delay, for scale
    y_step, _ = dj.step_response(num, den, GAINS, T, structure="PI", delay=0.26)
    y_step_fine, _ = dj.step_response(num, den, GAINS, fine, structure="PI", delay=0.26)
    error = np.max(np.abs(np.asarray(y) - np.asarray(y_fine)[::2]))
    step_error = np.max(np.abs(np.asarray(y_step) - np.asarray(y_step_fine)[::2]))
    assert error < 1e-5 and error < 1.5 * step_error
    # and against the independent RK4 delay line
    t_rk, y_rk = rk4_delay_response(num, den, delay, 2.0, 1.0, 0.0, 10.0, h=5e-4)
    assert np.max(np.abs(np.asarray(y) - np.interp(T, t_rk, y_rk))) < 2e-5


def _central(f, x, eps):
    return (f(x + eps) - f(x - eps)) / (2 * eps)


@functools.lru_cache
def _iae_and_grad(structure):
    def iae(values):
        return dj.expression_criterion(
            EXPRESSION, values, GAINS, T, TARGET, structure=structure, tf=0.1, max_delay=0.5
        )

    return jax.jit(jax.value_and_grad(iae))  # one compile per structure, the FD values too


@pytest.mark.parametrize(
    ("structure", "delay"),
    [("PIDF", 0.2345), ("PID", 0.2345), ("PIDF", 0.2)],
    ids=["PIDF-fractional", "PID-fractional", "PIDF-whole-step"],
)
def test_gradient_in_the_plant_parameters_and_dead_time(structure, delay):
    # at a whole-step delay the gradient is the right derivative, here the derivative (PIDF)
    value_and_grad = _iae_and_grad(structure)
    values = {**VALUES, "L": delay}
    _, grad = value_and_grad(values)
    for name in values:

        def along(x, name=name):
            return float(value_and_grad({**values, name: x})[0])

        expected = _central(along, values[name], 1e-6)
        assert float(grad[name]) == pytest.approx(expected, rel=1e-5, abs=1e-8), name


@pytest.mark.parametrize("delay", [None, 0.2345])
def test_gradient_in_the_gains_and_coefficients(delay):
    num = jnp.array([1.0])

    def iae(x):  # x = [Kp, Ki, Kd, a1, a2] of 1/(s^2 + a1 s + a2)
        den = jnp.concatenate([jnp.ones(1), x[3:]])
        return dj.criterion(num, den, x[:3], T, TARGET, structure="PID", delay=delay)

    value_and_grad = jax.jit(jax.value_and_grad(iae))
    x = jnp.array([*GAINS, 2.0, 1.0])
    _, grad = value_and_grad(x)
    for i in range(5):
        step = np.eye(5)[i] * 1e-6
        expected = (value_and_grad(x + step)[0] - value_and_grad(x - step)[0]) / 2e-6
        assert float(grad[i]) == pytest.approx(float(expected), rel=1e-5), i


def test_expression_helper_matches_coefficients():
    num, den, delay = EXPRESSION.evaluate(VALUES)
    y, _ = dj.expression_response(EXPRESSION, VALUES, GAINS, T, structure="PIDF", tf=0.1)
    y_coef, _ = dj.step_response(num, den, GAINS, T, structure="PIDF", tf=0.1, delay=delay)
    np.testing.assert_allclose(y, y_coef, atol=1e-14)
    # a string is parsed with the keys of values as the parameters
    y_text, _ = dj.expression_response(EXPRESSION.text, VALUES, GAINS, T, structure="PIDF", tf=0.1)
    np.testing.assert_allclose(y_text, y, atol=1e-14)


def test_load_response_is_the_packages():
    ours, _ = dj.step_response(
        [1.0], [1.0, 2.0, 1.0], GAINS, T, structure="PIDF", tf=0.1, load=True
    )
    _, _, load_y = closed_loops([1.0], [1.0, 2.0, 1.0], GAINS, "PIDF", 0.1)
    np.testing.assert_allclose(ours, control.step_response(load_y, T).outputs, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"t": np.array([0.0, 0.1, 0.3])}, "t: the grid must be uniform"),
        ({"t": np.array([0.0])}, "t: give a 1-D array of at least two"),
        ({"delay": 0.005}, "delay=0.005: give 0 or a dead time of at least one grid step"),
        ({"structure": "PIDF"}, "tf: PIDF needs"),
        ({"structure": "P"}, "structure='P': choose one of"),
        ({"gains": [1.0, 2.0]}, r"gains: give \[Kp, Ki, Kd\]"),
        ({"den": [2.0]}, "den: the plant needs at least one pole"),
    ],
)
def test_bad_input_is_one_line(kwargs, message):
    arguments = {"num": [1.0], "den": [1.0, 1.0], "gains": GAINS, "t": T, **kwargs}
    num, den, gains, t = (arguments.pop(k) for k in ("num", "den", "gains", "t"))
    with pytest.raises(ValueError, match=message):
        dj.step_response(num, den, gains, t, **arguments)
    with pytest.raises(ValueError, match="criterion='iae2': choose one of"):
        dj.criterion([1.0], [1.0, 1.0], GAINS, T, TARGET, criterion="iae2")
