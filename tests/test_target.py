import math

import control
import numpy as np
import pytest

from sostiae_jax import damping_ratio, natural_frequency, target_response, target_tf
from sostiae_jax.target import resample_target


def test_damping_ratio_matches_overshoot_of_the_formula():
    # the peak overshoot of a second-order system is exp(-pi zeta / sqrt(1 - zeta^2))
    for po in (0.5, 1.0, 5.0, 20.0, 60.0):
        zeta = damping_ratio(po)
        assert 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)) == pytest.approx(po)


def test_zero_overshoot_is_critically_damped():
    assert damping_ratio(0.0) == 1.0
    assert damping_ratio(1e-12) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("po", [-1.0, 100.0, 150.0, float("nan"), float("inf")])
def test_bad_overshoot_is_refused(po):
    with pytest.raises(ValueError, match="po="):
        damping_ratio(po)


@pytest.mark.parametrize("ts", [0.0, -2.0, float("nan")])
def test_bad_settling_time_is_refused(ts):
    with pytest.raises(ValueError, match="ts="):
        natural_frequency(ts, 0.8)


@pytest.mark.parametrize("ts, po", [(2.5, 1.0), (2.5, 0.0), (7.0, 20.0)])
def test_target_response_matches_python_control(ts, po):
    t = np.linspace(0, 5 * ts, 801)
    _, y = control.step_response(target_tf(ts, po), t)
    np.testing.assert_allclose(target_response(t, ts, po), y, atol=1e-10)


def test_target_settles_near_ts_in_the_two_percent_band():
    # eq. (2) is the 4/(zeta wn) envelope rule: the true 2 % settling time is a little shorter
    t = np.linspace(0, 12.5, 12501)
    info = control.step_info(target_response(t, 2.5, 1.0), t, yfinal=1.0)
    assert 0.7 * 2.5 < info["SettlingTime"] <= 2.5
    assert info["Overshoot"] == pytest.approx(1.0, abs=0.01)


def test_resample_target_interpolates_and_validates():
    t = np.linspace(0, 10, 11)
    np.testing.assert_allclose(resample_target(t, t * 2, np.array([0.5, 9.5])), [1.0, 19.0])
    with pytest.raises(ValueError, match="increasing"):
        resample_target(t[::-1], t, t)
    with pytest.raises(ValueError, match="span"):
        resample_target(t, t, np.array([0.0, 20.0]))
    with pytest.raises(ValueError, match="same length"):
        resample_target(t, t[:-1], t)
