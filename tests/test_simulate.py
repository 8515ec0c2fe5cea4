"""The array core against python-control and an independent exact-delay RK4."""

import control
import jax.numpy as jnp
import numpy as np
import pytest
from reference import controller, rk4_delay_response

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import as_plant
from sostiae_jax.simulate import LoopArrays, delay_step_response, step_response
from sostiae_jax.structures import derivative_mode

T = np.arange(0, 12.5 + 1e-9, 0.01)


def _loop(plant, structure, tf=0.0, h=0.01, delay_steps=0, pad=0):
    n = plant.order + pad
    a = -np.eye(n)
    a[: plant.order, : plant.order] = plant.a
    b = np.zeros(n)
    b[: plant.order] = plant.b
    c = np.zeros(n)
    c[: plant.order] = plant.c
    mode = derivative_mode(structure)
    return LoopArrays(
        jnp.asarray(a),
        jnp.asarray(b),
        jnp.asarray(c),
        jnp.asarray(plant.d),
        jnp.asarray(float(mode == 1)),
        jnp.asarray(float(mode == 2)),
        jnp.asarray(tf if tf else 1.0),
        jnp.asarray(h),
        jnp.asarray(delay_steps),
    )


@pytest.mark.parametrize(
    "num, den, gains, structure, tf",
    [
        ([1], [1, 1], (0.8218, 1.3517, 0.3), "PID", 0.0),  # biproper loop: y(0+) = Kd/(1+Kd)
        ([1], [1, 3, 3, 1], (2.8653, 1.1718, 2.6221), "PID", 0.0),  # impulse as a state jump
        ([-0.5, 1], [1, 3, 3, 1], (0.4, 0.3, 0.0), "PI", 0.0),
        ([1, 0.5], [1, 1], (1.0, 1.0, 0.3), "PIDF", 0.1),  # biproper plant
        ([1], [1, 1, 0], (0.5, 0.05, 0.8), "PIDF", 0.2),  # integrator
        ([1], [1, 1, -2], (4.0, 1.0, 2.0), "PID", 0.0),  # open-loop unstable
    ],
)
def test_step_response_matches_python_control(num, den, gains, structure, tf):
    plant = as_plant((num, den))
    y = step_response(_loop(plant, structure, tf, pad=2), jnp.asarray(gains), len(T) - 1)
    closed = control.feedback(controller(*gains, structure, tf) * control.tf(num, den), 1)
    _, expected = control.step_response(closed, T)
    np.testing.assert_allclose(np.asarray(y), expected, atol=1e-9)


@pytest.mark.parametrize(
    "num, den, delay, gains, structure",
    [
        ([1], [1, 1], 1.0, (0.5, 0.5, 0.0), "PI"),
        ([1], [1, 2, 1], 0.5, (1.0, 0.6, 0.5), "PID"),
    ],
)
def test_exact_delay_matches_rk4_delay_line(num, den, delay, gains, structure):
    t_end = 15.0
    t = np.arange(0, t_end + 1e-9, 0.01)
    plant = as_plant((num, den))
    loop = _loop(plant, structure, h=0.01, delay_steps=int(round(delay / 0.01)))
    y = np.asarray(delay_step_response(loop, jnp.asarray(gains), len(t) - 1, 128))
    t_ref, y_ref = rk4_delay_response(num, den, delay, *gains, t_end)
    assert np.max(np.abs(y - np.interp(t, t_ref, y_ref))) < 2e-3


def test_unstable_gains_stay_finite():
    plant = as_plant(([1], [1, 3, 3, 1]))
    y = step_response(_loop(plant, "PID"), jnp.asarray([50.0, 50.0, 0.0]), 5000)
    assert np.all(np.isfinite(np.asarray(y)))
