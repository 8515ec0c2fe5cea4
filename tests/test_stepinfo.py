"""Batched step-response figures vs ``control.step_info`` on the same samples."""

import math

import control
import numpy as np
import pytest

from sostiae_jax.stepinfo import step_info

S = control.tf("s")


def _response(system, t):
    return control.step_response(system, t).outputs


T30 = np.linspace(0.0, 30.0, 3001)
# (name, t, y, final): python-control defines every figure of these
DEFINED = [
    ("underdamped", T30, _response(1 / (S**2 + 0.6 * S + 1), T30), 1.0),
    ("overdamped", T30, _response(1 / ((S + 1) * (3 * S + 1)), T30), 1.0),
    ("biproper jump at t = 0", T30, _response((2 * S + 1) / (S + 1), T30), 1.0),
    ("non-minimum phase", T30, _response((1 - 2 * S) / (S + 1) ** 2, T30), 1.0),
    ("negative final value", T30, _response(-2 / (S**2 + S + 1), T30), -2.0),
    ("never settles in the horizon", T30, _response(1 / (S**2 + 0.04 * S + 1), T30), 1.0),
]


def _expected(t, y, final):
    info = control.step_info(y, t, yfinal=final, SettlingTimeThreshold=0.02)
    return {
        "settling_time": info["SettlingTime"],
        "overshoot": info["Overshoot"],
        "rise_time": info["RiseTime"],
        "peak": info["Peak"],
        "peak_time": info["PeakTime"],
        "undershoot": info["Undershoot"],
    }


def _assert_matches(info, k, expected):
    for name, value in expected.items():
        got = getattr(info, name)[k]
        if math.isnan(value):  # python-control: not defined within the horizon
            assert got == math.inf, name
        elif name in ("overshoot", "undershoot"):
            assert got == pytest.approx(value, abs=1e-9), name
        else:
            assert got == value, name  # the same sample, exactly


@pytest.mark.parametrize("name, t, y, final", DEFINED, ids=[case[0] for case in DEFINED])
def test_figures_equal_python_control(name, t, y, final):
    info = step_info(t, y[None], np.array([final]))
    _assert_matches(info, 0, _expected(t, y, final))


def test_one_batch_gives_each_case_its_own_figures():
    y = np.stack([case[2] for case in DEFINED])
    final = np.array([case[3] for case in DEFINED])
    info = step_info(T30, y, final)
    assert math.isnan(_expected(T30, DEFINED[-1][2], 1.0)["settling_time"])
    for k, case in enumerate(DEFINED):
        _assert_matches(info, k, _expected(*case[1:]))


def test_a_response_that_never_reaches_90_percent():
    # control.step_info raises IndexError (no sample reaches the upper rise limit)
    t = np.linspace(0.0, 10.0, 1001)
    y = 1.0 - np.exp(-t / 10.0)  # 63 % at the horizon
    with pytest.raises(IndexError):
        control.step_info(y, t, yfinal=1.0)
    info = step_info(t, y[None], np.array([1.0]))
    assert info.rise_time[0] == math.inf and info.settling_time[0] == math.inf
    assert info.overshoot[0] == 0.0 and info.undershoot[0] == 0.0
    assert info.peak[0] == y[-1] and info.peak_time[0] == t[-1]


def test_a_zero_final_value():
    # relative band and rise limits do not exist; the peak does
    t = np.linspace(0.0, 10.0, 1001)
    y = t * np.exp(-t)
    info = step_info(t, y[None], np.array([0.0]))
    assert info.rise_time[0] == math.inf and info.settling_time[0] == math.inf
    assert info.overshoot[0] == 0.0 and info.undershoot[0] == 0.0
    assert info.peak[0] == np.max(y) and info.peak_time[0] == pytest.approx(1.0)


def test_unusable_cases_give_inf_never_nan():
    t = np.linspace(0.0, 1.0, 11)
    y = np.stack([t, np.where(t > 0.5, np.nan, t), t])
    info = step_info(t, y, np.array([np.inf, 1.0, 1.0]), count=np.array([11, 11, 0]))
    for name in info._fields:
        assert np.all(getattr(info, name) == math.inf), name


def test_padded_cases_with_their_own_horizons():
    counts = [3001, 1501, 2201, 801]
    cases = [DEFINED[0], DEFINED[2], DEFINED[4], DEFINED[5]]
    length = max(counts)
    t = np.full((len(cases), length), 1e9)  # padding that must be ignored
    y = np.full((len(cases), length), 1e9)
    for k, (case, n) in enumerate(zip(cases, counts, strict=True)):
        scale = 1.0 + 0.5 * k  # each case on its own grid
        t[k, :n] = case[1][:n] * scale
        y[k, :n] = case[2][:n]
    final = np.array([case[3] for case in cases])
    info = step_info(t, y, final, count=np.array(counts))
    for k, n in enumerate(counts):
        _assert_matches(info, k, _expected(t[k, :n], y[k, :n], final[k]))
        alone = step_info(t[k, :n], y[k, :n][None], final[k : k + 1])
        for name in info._fields:
            assert getattr(info, name)[k] == getattr(alone, name)[0], name


def test_settling_band_and_rise_limits_are_parameters():
    t, y, final = DEFINED[0][1:]
    info = step_info(
        t, y[None], np.array([final]), settling_threshold=0.05, rise_limits=(0.05, 0.95)
    )
    expected = control.step_info(
        y, t, yfinal=final, SettlingTimeThreshold=0.05, RiseTimeLimits=(0.05, 0.95)
    )
    assert info.settling_time[0] == expected["SettlingTime"]
    assert info.rise_time[0] == expected["RiseTime"]


def test_figures_read_by_name_or_attribute():
    t, y, final = DEFINED[0][1:]
    info = step_info(t, y[None], np.array([final]))
    assert info["overshoot"] is info.overshoot and info[0] is info.settling_time
