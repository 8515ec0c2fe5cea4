"""The controller law (continuous and sampled, 2-DOF) against python-control arithmetic.

Every expected value comes from :mod:`reference` (``controller``, ``reference_part``,
``sampled_controller``) or from the backward-Euler 2-DOF law written here with python-control,
evaluated by ``TransferFunction.__call__``; never from the package's own output.
"""

import control
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
from reference import controller, reference_part, sampled_controller

import sostiae_jax  # noqa: F401  (enables float64)
from sostiae_jax import controller as ctl
from sostiae_jax.plant import as_plant

S_POINTS = np.array([0.05j, 0.7j, 3.0j, 40.0j, 0.3 + 2.0j, -0.5 + 0.1j, 2.0])
H = 0.1
Z_POINTS = np.exp(1j * np.array([1e-3, 0.2, 1.0, 2.5, np.pi]) * 1.0) * np.array(
    [1.0, 1.0, 1.0, 0.9, 1.0]
)

#: (structure, (Kp, Ki, Kd), Tf)
LAWS = [
    ("PI", (1.3, 0.7, 0.0), 0.0),
    ("PI", (1.3, 0.0, 0.0), 0.0),  # P only: no pole at all
    ("PID", (2.0, 1.0, 0.5), 0.0),
    ("PID", (2.0, 0.0, 0.5), 0.0),  # PD: no pole at 0
    ("PIDF", (2.0, 1.0, 0.5), 0.1),
    ("PIDF", (0.8, 0.3, 1.5), 2.0),
    ("PIDF", (2.0, 0.0, 0.5), 0.1),
]
WEIGHTS = [(1.0, 1.0), (0.0, 0.0), (0.5, 1.0), (1.0, 0.5), (0.5, 0.0)]


def _tf(value):
    """A scalar from python-control arithmetic (``kp + 0``) as a static-gain TF."""
    if isinstance(value, control.TransferFunction):
        return value
    return control.tf([float(value)], [1.0])


def _sampled_reference(kp, ki, kd, structure, tf, h, b, c):
    """F(z) = Kp b + Ki h z/(z-1) + c Kd/(Tf + h z/(z-1)) (MATLAB pid2, backward Euler)."""
    z = control.tf([1, 0], [1], h)
    value = kp * b + ki * h * z / (z - 1)
    if structure != "PI" and kd != 0.0 and c != 0.0:
        value = value + c * kd / ((tf if structure == "PIDF" else 0.0) + h * z / (z - 1))
    return control.minreal(value, verbose=False)


def _assert_same_roots(got, expected, tol=1e-8):
    """The same multiset of complex roots (matched by an optimal assignment)."""
    got, expected = np.atleast_1d(got), np.atleast_1d(expected)
    assert got.size == expected.size, (got, expected)
    if got.size == 0:
        return
    cost = np.abs(got[:, None] - expected[None, :])
    rows, cols = scipy.optimize.linear_sum_assignment(cost)
    scale = np.maximum(1.0, np.abs(expected[cols]))
    assert np.all(cost[rows, cols] <= tol * scale), (got, expected)


@pytest.mark.parametrize("b, c", WEIGHTS)
@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_continuous_law_matches_python_control(structure, gains, tf, b, c):
    law = ctl.law_for(np.array(gains), structure, tf, b=b, c=c)
    feedback, reference = ctl.frequency_response(law, S_POINTS)
    expected_c = _tf(controller(*gains, structure, tf))(S_POINTS)
    expected_f = _tf(reference_part(*gains, structure, tf, b, c))(S_POINTS)
    np.testing.assert_allclose(feedback, expected_c, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(reference, expected_f, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("b, c", WEIGHTS)
@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_sampled_law_matches_backward_euler(structure, gains, tf, b, c):
    law = ctl.law_for(np.array(gains), structure, tf, sample_time=H, b=b, c=c)
    feedback, reference = ctl.frequency_response(law, Z_POINTS)
    expected_c = _tf(sampled_controller(*gains, structure, tf, H))(Z_POINTS)
    expected_f = _tf(_sampled_reference(*gains, structure, tf, H, b, c))(Z_POINTS)
    np.testing.assert_allclose(feedback, expected_c, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(reference, expected_f, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_controller_tf_is_python_controls_controller(structure, gains, tf):
    got = ctl.controller_tf(*gains, structure, tf)
    expected = control.minreal(_tf(controller(*gains, structure, tf)), verbose=False)
    assert got.isctime()  # dt = 0 (None for a static gain, python-control's convention)
    np.testing.assert_allclose(got(S_POINTS), expected(S_POINTS), rtol=1e-12)
    _assert_same_roots(control.poles(got), control.poles(expected))


@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_sampled_controller_tf_is_the_backward_euler_pid(structure, gains, tf):
    got = ctl.controller_tf(*gains, structure, tf, sample_time=H)
    expected = _tf(sampled_controller(*gains, structure, tf, H))
    assert got.dt == H
    np.testing.assert_allclose(got(Z_POINTS), expected(Z_POINTS), rtol=1e-10)
    _assert_same_roots(control.poles(got), control.poles(expected) if expected.dt else [])


@pytest.mark.parametrize("b, c", WEIGHTS)
@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_reference_tf_is_python_controls_setpoint_part(structure, gains, tf, b, c):
    got = ctl.reference_tf(*gains, structure, tf, b=b, c=c)
    expected = control.minreal(_tf(reference_part(*gains, structure, tf, b, c)), verbose=False)
    np.testing.assert_allclose(got(S_POINTS), expected(S_POINTS), rtol=1e-12, atol=1e-12)
    _assert_same_roots(control.poles(got), control.poles(expected))
    sampled = ctl.reference_tf(*gains, structure, tf, sample_time=H, b=b, c=c)
    expected_z = _tf(_sampled_reference(*gains, structure, tf, H, b, c))
    assert sampled.dt == H
    np.testing.assert_allclose(sampled(Z_POINTS), expected_z(Z_POINTS), rtol=1e-10, atol=1e-12)
    _assert_same_roots(control.poles(sampled), control.poles(expected_z) if expected_z.dt else [])


def test_one_dof_reference_tf_equals_controller_tf():
    for structure, gains, tf in LAWS:
        for sample_time in (None, H):
            one = ctl.reference_tf(*gains, structure, tf, sample_time)
            other = ctl.controller_tf(*gains, structure, tf, sample_time)
            np.testing.assert_allclose(one.num[0][0], other.num[0][0], rtol=1e-14)
            np.testing.assert_allclose(one.den[0][0], other.den[0][0], rtol=1e-14)


def test_terms_with_zero_gain_leave_their_poles_out():
    np.testing.assert_array_equal(ctl.controller_tf(1.0, 0.5, 0.0, "PI").den[0][0], [1.0, 0.0])
    np.testing.assert_array_equal(ctl.controller_tf(1.0, 0.5, 2.0, "PID").den[0][0], [1.0, 0.0])
    assert len(ctl.controller_tf(1.0, 0.0, 0.0, "PI").den[0][0]) == 1  # P: a static gain
    pd = ctl.controller_tf(1.0, 0.0, 0.3, "PIDF", tf=0.1)
    _assert_same_roots(control.poles(pd), [-10.0])  # the filter only, no pole at 0
    assert np.all(np.abs(control.poles(ctl.controller_tf(1.0, 0.0, 0.3, "PID", 0.0, H))) < 1e-12)
    pd_z = ctl.controller_tf(1.0, 0.0, 0.3, "PIDF", 0.1, H)
    _assert_same_roots(control.poles(pd_z), [0.1 / 0.2])  # Tf/(Tf + h), no pole at 1
    # the setpoint part with c = 0 has no filter pole
    _assert_same_roots(control.poles(ctl.reference_tf(1.0, 0.5, 0.3, "PIDF", 0.1, c=0.0)), [0.0])


def test_controller_tf_doctest_polynomial():
    got = ctl.controller_tf(2.0, 1.0, 0.5, "PID")
    np.testing.assert_allclose(got.num[0][0], [0.5, 2.0, 1.0])
    np.testing.assert_allclose(got.den[0][0], [1.0, 0.0])


@pytest.mark.parametrize("structure, gains, tf", LAWS)
def test_high_frequency_gain(structure, gains, tf):
    kp, _, kd = gains
    law = ctl.law_for(np.array(gains), structure, tf, b=0.5, c=0.0)
    expected = {"PI": kp, "PID": np.inf, "PIDF": kp + kd / tf if tf else kp}[structure]
    assert float(ctl.high_frequency_gain(law)) == pytest.approx(expected, rel=1e-14)
    sampled = ctl.law_for(np.array(gains), structure, tf, sample_time=H, b=0.5, c=0.0)
    nyquist = abs(complex(_tf(sampled_controller(*gains, structure, tf, H))(-1.0)))
    assert float(ctl.high_frequency_gain(sampled, sampled=True)) == pytest.approx(nyquist, 1e-12)
    # continuous, far above every corner, |C(j w)| tends to it
    far = abs(ctl.frequency_response(law, np.array([1e7j]))[0][0])
    if np.isfinite(expected):
        assert far == pytest.approx(expected, rel=1e-6)


def test_numpy_and_jax_give_the_same_batched_law():
    structures = ["PI", "PID", "PIDF", "PIDF", "PID"]
    gains = np.array(
        [[1.3, 0.7, 0.0], [2.0, 1.0, 0.5], [2.0, 1.0, 0.5], [0.8, 0.0, 1.5], [1, 0, 2]]
    )
    flags = np.array([ctl.structure_flags(s) for s in structures])
    tf = np.array([1.0, 1.0, 0.1, 2.0, 1.0])
    b = np.array([1.0, 0.5, 0.0, 1.0, 0.5])
    c = np.array([0.0, 1.0, 0.5, 0.0, 1.0])
    for sampled in (False, True):
        laws = []
        for xp in (np, jnp):
            args = (xp.asarray(gains), xp.asarray(flags[:, 0]), xp.asarray(flags[:, 1]))
            if sampled:
                law = ctl.sampled_law(*args, xp.asarray(tf), H, xp.asarray(b), xp.asarray(c), xp)
            else:
                law = ctl.continuous_law(*args, xp.asarray(tf), xp.asarray(b), xp.asarray(c), xp)
            points = Z_POINTS if sampled else S_POINTS
            laws.append((law, ctl.frequency_response(law, xp.asarray(points), xp)))
            laws[-1] += (ctl.high_frequency_gain(law, sampled, xp),)
        (law_np, (c_np, f_np), hf_np), (law_jx, (c_jx, f_jx), hf_jx) = laws
        for leaf_np, leaf_jx in zip(law_np, law_jx, strict=True):
            np.testing.assert_allclose(np.asarray(leaf_jx), leaf_np, rtol=1e-15, atol=0)
        np.testing.assert_allclose(np.asarray(c_jx), c_np, rtol=1e-13)
        np.testing.assert_allclose(np.asarray(f_jx), f_np, rtol=1e-13)
        np.testing.assert_allclose(np.asarray(hf_jx), hf_np, rtol=1e-13)
        # and each lane of the batch is the law of its structure alone
        for i, structure in enumerate(structures):
            alone = ctl.law_for(gains[i], structure, tf[i], H if sampled else None, b[i], c[i])
            points = Z_POINTS if sampled else S_POINTS
            expected = ctl.frequency_response(alone, points)
            np.testing.assert_allclose(c_np[i], expected[0], rtol=1e-13)
            np.testing.assert_allclose(f_np[i], expected[1], rtol=1e-13)
            if sampled:
                reference = _tf(sampled_controller(*gains[i], structure, tf[i], H))(points)
            else:
                reference = _tf(controller(*gains[i], structure, tf[i]))(points)
            np.testing.assert_allclose(c_np[i], reference, rtol=1e-10)


STRICT = as_plant(([1], [1, 3, 3, 1]))
BIPROPER = as_plant(([1, 0.5], [1, 1]))
REL1_DELAY = as_plant(([1], [1, 1]), delay=0.5)


@pytest.mark.parametrize(
    "structure, plant, tf, sample_time, named",
    [
        ("PIX", STRICT, None, None, "structure="),
        (3, STRICT, None, None, "structure="),
        ("PIDF", STRICT, None, None, "tf"),
        ("PIDF", STRICT, -0.1, None, "tf=-0.1"),
        ("PIDF", STRICT, 0.0, None, "tf=0.0"),
        ("PIDF", STRICT, float("nan"), None, "tf=nan"),
        ("PIDF", STRICT, "fast", None, "tf='fast'"),
        ("PID", BIPROPER, None, None, "structure"),
        ("PID", REL1_DELAY, None, None, "structure"),
    ],
)
def test_validate_structure_errors_name_the_argument(structure, plant, tf, sample_time, named):
    with pytest.raises(ValueError) as error:
        ctl.validate_structure(structure, plant, tf, sample_time)
    message = str(error.value)
    assert message.startswith(named) and "\n" not in message


def test_validate_structure_accepts_and_normalises():
    assert ctl.validate_structure("pidf", STRICT, "0.2") == ("PIDF", 0.2)
    assert ctl.validate_structure("pi", STRICT, 5.0) == ("PI", 0.0)  # tf ignored
    assert ctl.validate_structure("PID", STRICT, None) == ("PID", 0.0)
    # a sampled ideal PID is proper on every plant
    assert ctl.validate_structure("PID", BIPROPER, None, 0.1) == ("PID", 0.0)
    assert ctl.validate_structure("PID", REL1_DELAY, None, 0.1) == ("PID", 0.0)
    # a relative-degree-2 plant with a dead time is fine for ideal PID
    assert ctl.validate_structure("PID", as_plant(([1], [1, 2, 1]), delay=0.5), None)[0] == "PID"
    with pytest.raises(ValueError, match=r"^structure='PIX'"):
        ctl.controller_tf(1.0, 1.0, 0.0, "PIX")
