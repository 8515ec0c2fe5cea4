"""sostiae_jax.result: records, JSON, CSV, DataFrames, array views, reprs and the controller
and loop transfer functions of a result.

Two small tunes (one compiled shape, 4 starts) give real results; edge cases (an inf figure, a
sampled or 2-DOF controller) are made from them with ``dataclasses.replace``, without tuning.
"""

import csv
import dataclasses
import io
import json
import math

import control
import numpy as np
import pytest
from reference import controller as reference_controller
from reference import reference_part, sampled_controller

import sostiae_jax as sj
from sostiae_jax.result import ROBUST_KEYS

NEW_KEYS = (
    "criterion",
    "load_iae",
    "load_peak",
    "mt",
    "setpoint_weight",
    "derivative_weight",
    "sample_time",
)


@pytest.fixture(scope="module")
def results():
    """A PID on 1/(s+1)^3 (2-DOF, b = 0.5, Ms limit) and a PI on 1/(s+1)^2, Ts = 2.5, PO = 1."""
    pid = sj.make_case("1/(s+1)^3", 2.5, 1.0, "PID", setpoint_weight=0.5, name="third")
    pi = sj.make_case("1/(s+1)^2", 2.5, 1.0, "PI")
    options = sj.TuneOptions(starts=4)
    return sj.tune_cases([pid], options)[0], sj.tune_cases([pi], options)[0]


@pytest.fixture(scope="module")
def batch(results):
    pid, pi = results
    unstable = dataclasses.replace(
        pi,
        stable=False,
        status=sj.Status.NO_STABLE_SOLUTION,
        settling_time=math.inf,
        overshoot=math.inf,
        rise_time=math.inf,
    )
    return sj.BatchResult([pid, pi, unstable])


def _equal(a, b):
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return a == b


# --- records, JSON, CSV -------------------------------------------------------------------


def test_record_keys_are_result_keys_in_order(results):
    for result in results:
        record = result.to_dict()
        assert tuple(record) == sj.RESULT_KEYS
        assert set(NEW_KEYS) <= set(record)
        assert list(json.loads(result.to_json())) == list(sj.RESULT_KEYS)


def test_record_values(results):
    pid, pi = results
    record = pid.to_dict()
    assert record["name"] == "third" and record["structure"] == "PID"
    assert record["status"] == "successful" and record["stable"] is True
    assert record["setpoint_weight"] == 0.5 and record["derivative_weight"] == 1.0
    assert record["criterion"] == "iae" and record["load_weight"] == 0.0
    assert record["kp"] == pid.kp and record["ms"] == pid.ms and record["mt"] == pid.mt
    assert record["load_iae"] > 0 and record["load_peak"] > 0
    assert isinstance(record["starts"], int) and record["starts"] == 4
    assert pi.to_dict()["kd"] == 0.0


def test_unused_options_and_non_finite_figures_are_none(results, batch):
    pid, pi = results
    for record in (pid.to_dict(), pi.to_dict()):
        assert record["tf"] is None  # no filter: PI and ideal PID
        assert record["sample_time"] is None
        assert record["ms_max"] is record["mt_max"] is record["u_max"] is None
        assert record["noise_max"] is None
    assert pid.to_dict()["noise_gain"] is None  # ideal derivative: infinite
    assert pi.to_dict()["gain_margin"] is None  # the phase never reaches -180
    limited = dataclasses.replace(pid, ms_max=1.6, structure="PIDF", tf=0.1).to_dict()
    assert limited["ms_max"] == 1.6 and limited["tf"] == 0.1
    unstable = batch[2].to_dict()
    assert unstable["settling_time"] is unstable["overshoot"] is unstable["rise_time"] is None
    assert unstable["status"] == "no_stable_solution" and unstable["stable"] is False
    text = batch[2].to_json()
    assert "NaN" not in text and "Infinity" not in text and '"settling_time": null' in text
    for record in batch.records():
        assert not any(isinstance(v, float) and not math.isfinite(v) for v in record.values())


def test_batch_json_and_csv(batch, tmp_path):
    records = batch.records()
    assert json.loads(batch.to_json()) == records
    path = tmp_path / "batch.csv"
    text = batch.to_csv(str(path))
    assert path.read_text() == text
    rows = list(csv.DictReader(io.StringIO(text)))
    assert list(rows[0]) == list(sj.RESULT_KEYS) and len(rows) == 3
    for row, record in zip(rows, records, strict=True):
        for key, value in record.items():
            if value is None:
                assert row[key] == ""
            elif isinstance(value, float):
                assert float(row[key]) == value  # full precision
            else:
                assert row[key] == str(value)


def test_to_dataframe_columns_and_values(batch):
    pytest.importorskip("pandas")
    frame = batch.to_dataframe()
    assert list(frame.columns) == list(sj.RESULT_KEYS) and len(frame) == 3
    for row, record in zip(frame.to_dict("records"), batch.records(), strict=True):
        for key in sj.RESULT_KEYS:
            assert _equal(record[key], row[key]), key
    assert frame["sample_time"].dtype == float  # None throughout: NaN, not objects
    assert frame["status"].tolist() == ["successful", "successful", "no_stable_solution"]


# --- array views --------------------------------------------------------------------------


def test_array_views(results, batch):
    pid, pi = results
    assert len(batch) == 3 and list(batch)[:2] == [pid, pi]
    np.testing.assert_array_equal(batch.kp, [pid.kp, pi.kp, pi.kp])
    assert batch.kp.dtype == float and batch.kp.shape == (3,)
    assert batch.stable.dtype == bool and batch.stable.tolist() == [True, True, False]
    assert batch.status.tolist() == [0, 0, int(sj.Status.NO_STABLE_SOLUTION)]
    assert batch.settling_time[2] == math.inf  # the view keeps inf (records say None)
    assert np.isnan(batch.sample_time).all() and np.isnan(batch.ms_max).all()
    assert batch.structure.tolist() == ["PID", "PI", "PI"] and batch.name[0] == "third"
    assert batch.setpoint_weight.tolist() == [0.5, 1.0, 1.0]
    for key in sj.RESULT_KEYS:
        assert len(getattr(batch, key)) == 3
    head = batch[:2]
    assert isinstance(head, sj.BatchResult) and len(head) == 2 and head[1] is pi
    with pytest.raises(AttributeError, match="RESULT_KEYS"):
        batch.kpp  # noqa: B018


# --- reprs --------------------------------------------------------------------------------


def test_tune_result_repr(results):
    pid, pi = results
    for result in results:
        text = repr(result)
        assert " object at 0x" not in text and text.startswith("TuneResult(")
        assert result.structure in text and result.status.label in text
        assert f"Kp={result.kp:.4g}" in text and f"Ki={result.ki:.4g}" in text
        assert f"IAE {result.iae:.4g}" in text and f"Ts {result.settling_time:.4g} s" in text
        assert "Ts=2.5 s, PO=1 %" in text and "\n" not in text
    assert "third" in repr(pid)
    assert "Tf=0.1" in repr(dataclasses.replace(pid, structure="PIDF", tf=0.1))
    assert "h=0.05 s" in repr(dataclasses.replace(pid, sample_time=0.05))


def test_batch_result_repr(batch):
    text = repr(batch)
    assert " object at 0x" not in text
    first = text.splitlines()[0]
    assert first.startswith("BatchResult(3 cases: 2 successful, 1 no_stable_solution")
    assert "objective min" in first and "median" in first
    assert text.count("TuneResult(") == 3
    many = sj.BatchResult([batch[0]] * 7)
    assert repr(many).count("TuneResult(") == 5 and "(2 more)" in repr(many)
    assert repr(sj.BatchResult([])) == "BatchResult(0 cases)"
    broken = dataclasses.replace(batch[0], objective=math.nan)
    assert "no finite objective" in repr(sj.BatchResult([broken]))


def test_robust_result_repr_and_record(results):
    pid, _ = results
    members = sj.BatchResult([pid, dataclasses.replace(pid, settling_time=9.0)])
    robust = sj.RobustResult(
        structure="PID",
        kp=pid.kp,
        ki=pid.ki,
        kd=pid.kd,
        tf=0.0,
        aggregate="max",
        objective=1.25,
        stable=True,
        status=sj.Status.SUCCESSFUL,
        members=members,
    )
    text = repr(robust)
    assert " object at 0x" not in text and text.startswith("RobustResult(PID for 2 members, max")
    assert "worst Ts 9 s" in text and f"Kp={pid.kp:.4g}" in text and "successful" in text
    record = robust.to_dict()
    assert list(record) == [*ROBUST_KEYS, "members"] and len(record["members"]) == 2
    assert record["settling_time"] == 9.0 and record["unstable_members"] == []
    assert json.loads(robust.to_json()) == record


# --- controller, reference controller, loop -----------------------------------------------


def _response(system, omega):
    return np.array([complex(system(1j * w)) for w in omega])


OMEGA = np.logspace(-2, 2, 9)


def test_controller_and_reference_controller(results):
    pid, pi = results
    c = pid.controller()
    assert isinstance(c, control.TransferFunction) and c.isctime()
    want = reference_controller(pid.kp, pid.ki, pid.kd, "PID")
    np.testing.assert_allclose(_response(c, OMEGA), _response(want, OMEGA), rtol=1e-10)
    f = pid.reference_controller()  # b = 0.5 on the proportional term
    want = reference_part(pid.kp, pid.ki, pid.kd, "PID", b=0.5)
    np.testing.assert_allclose(_response(f, OMEGA), _response(want, OMEGA), rtol=1e-10)
    g = pi.controller()
    np.testing.assert_allclose(
        _response(g, OMEGA), _response(pi.kp + pi.ki / control.tf("s"), OMEGA), rtol=1e-10
    )
    np.testing.assert_allclose(
        _response(pi.reference_controller(), OMEGA), _response(g, OMEGA), rtol=1e-12
    )


def test_loop_is_the_closed_loop_from_the_setpoint(results):
    for result in results:
        loop = result.loop()
        plant = control.tf(result.plant.num, result.plant.den)
        feedback = reference_controller(result.kp, result.ki, result.kd, result.structure)
        reference = reference_part(
            result.kp, result.ki, result.kd, result.structure, b=result.setpoint_weight
        )
        g, c, f = (_response(x, OMEGA) for x in (plant, feedback, reference))
        np.testing.assert_allclose(_response(loop, OMEGA), g * f / (1 + g * c), rtol=1e-9)
        assert float(np.real(control.dcgain(loop))) == pytest.approx(1.0)  # integral action
        np.testing.assert_allclose(
            np.sort_complex(loop.poles()), np.sort_complex(result.poles), rtol=1e-6, atol=1e-9
        )


def test_sampled_controller_and_loop(results):
    _, pi = results
    h = 0.05
    sampled = dataclasses.replace(pi, sample_time=h, plant=sj.as_plant(pi.plant, delay=0.1))
    c = sampled.controller()
    assert c.dt == h
    want = sampled_controller(pi.kp, pi.ki, 0.0, "PI", 0.0, h)
    z = np.exp(1j * OMEGA[:5] * h)
    np.testing.assert_allclose([c(p) for p in z], [want(p) for p in z], rtol=1e-10)
    loop = sampled.loop()
    assert loop.dt == h
    plant = control.c2d(control.tf(pi.plant.num, pi.plant.den), h, "zoh")
    g = np.array([plant(p) for p in z]) * z**-2  # 0.1 s = two samples of dead time
    c = np.array([want(p) for p in z])
    np.testing.assert_allclose([loop(p) for p in z], c * g / (1 + c * g), rtol=1e-9)
