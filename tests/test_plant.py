import control
import numpy as np
import pytest

from sostiae_jax import as_plant


def _response(plant, omega):
    s = 1j * omega
    return plant.c @ np.linalg.solve(s * np.eye(plant.order) - plant.a, plant.b) + plant.d


@pytest.mark.parametrize(
    "given",
    [
        control.tf([1], [1, 3, 3, 1]),
        control.ss(control.tf([-0.5, 1], [1, 3, 3, 1])),
        ([1, 0.5], [1, 1]),
        ([1], [1, 8, 28, 56, 70, 56, 28, 8, 1]),
        "1/(s*(s+1))",
    ],
)
def test_realisation_matches_the_transfer_function(given):
    plant = as_plant(given)
    reference = plant.tf()
    for omega in (0.1, 1.0, 7.0):
        expected = complex(reference(1j * omega))
        assert _response(plant, omega) == pytest.approx(expected, rel=1e-9)


def test_delay_adds_to_expression_delay():
    plant = as_plant("exp(-0.5*s)/(s+1)", delay=0.25)
    assert plant.delay == pytest.approx(0.75)
    assert plant.frequency_response(np.array([2.0]))[0] == pytest.approx(np.exp(-1.5j) / (2j + 1))


@pytest.mark.parametrize(
    "given, kwargs, fragment",
    [
        (([1, 2, 3], [1, 1]), {}, "improper"),
        (([1], []), {}, "den: empty"),
        (([0, 0], [1, 1]), {}, "num: the polynomial is all zeros"),
        (([1], [1, float("nan")]), {}, "finite"),
        (([1], [1e-300, 1e300, 1]), {}, "overflow"),
        (([1], [2]), {}, "static gain"),
        (([1], [1, 1]), {"delay": -1}, "delay"),
        (([1], [1, 1]), {"delay": float("inf")}, "delay"),
        (control.tf([[[1], [1]]], [[[1, 1], [1, 2]]]), {}, "SISO"),
        (control.tf([1], [1, 1], 0.1), {}, "continuous-time"),
        (42, {}, "cannot use"),
        ((["a"], [1, 1]), {}, "num: coefficients must be numbers"),
    ],
)
def test_bad_plants_give_one_line_errors(given, kwargs, fragment):
    with pytest.raises(ValueError) as info:
        as_plant(given, **kwargs)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


def test_the_realisation_is_scipys_controller_canonical_form_balanced():
    """The package builds tf2ss's matrices itself (importing scipy.signal costs a second of a
    command-line run): they must be scipy's, to the bit, then balanced, including numerators
    with leading coefficients at zero or within 1e-14 of it (scipy's normalize zeroes them)."""
    import warnings

    import scipy.linalg
    import scipy.signal

    from sostiae_jax.plant import _realise

    rng = np.random.default_rng(3)
    pairs = [([0.0, 1.0], [1.0, 2.0, 1.0]), ([1e-16, 1.0, 1.0], [1.0, 2.0, 1.0]), ([2, 1], [3, 1])]
    for _ in range(60):
        order = int(rng.integers(1, 9))
        pairs.append((rng.normal(size=int(rng.integers(1, order + 2))), rng.normal(size=order + 1)))
    for num, den in pairs:
        num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", scipy.signal.BadCoefficients)
            a, b, c, d = scipy.signal.tf2ss(num, den)
        balanced, (scale, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
        got = _realise(num, den)
        np.testing.assert_array_equal(got[0], balanced)
        np.testing.assert_array_equal(got[1], b[:, 0] / scale)
        np.testing.assert_array_equal(got[2], c[0] * scale)
        assert got[3] == d[0, 0]


def test_the_balancing_is_scipys_matrix_balance_to_the_bit():
    """``_balanced`` (LAPACK's dgebal scaling, written in Python so that a run need not import
    scipy.linalg) against ``scipy.linalg.matrix_balance(permute=False, separate=True)`` on
    companion matrices of polynomials with spread roots, integer and widely scaled
    coefficients, general matrices with entries over eight decades, and zero rows/columns."""
    import scipy.linalg

    from sostiae_jax.plant import _balanced

    rng = np.random.default_rng(5)

    def companion(den):
        den = np.asarray(den, dtype=float) / den[0]
        a = np.zeros((den.size - 1, den.size - 1))
        a[0] = -den[1:]
        a[1:, :-1] = np.eye(den.size - 2)
        return a

    matrices = [companion(np.poly(-np.ones(k))) for k in range(1, 9)]
    matrices.append(np.array([[0.0, 1.0], [0.0, 0.0]]))  # an integrator's zero column
    for trial in range(4000):
        order = int(rng.integers(1, 10))
        kind = trial % 4
        if kind == 0:
            matrices.append(companion(np.poly(-np.exp(rng.uniform(-5, 5, order)))))
        elif kind == 1:
            matrices.append(companion(np.r_[1.0, rng.integers(0, 20, order)]))
        elif kind == 2:
            signs = rng.choice([-1.0, 1.0], order)
            matrices.append(companion(np.r_[1.0, signs * 10.0 ** rng.uniform(-6, 6, order)]))
        else:
            spread = 10.0 ** rng.uniform(-4, 4, (order, order))
            matrices.append(rng.normal(size=(order, order)) * spread)
    moved = 0
    for a in matrices:
        expected, (scale, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
        got, got_scale = _balanced(a.shape[0], np.ascontiguousarray(a).tobytes())
        np.testing.assert_array_equal(np.reshape(got, a.shape), expected)
        np.testing.assert_array_equal(got_scale, scale)
        moved += bool(np.any(scale != 1.0))
    assert moved > len(matrices) // 4  # the comparison covers real rescalings


def test_the_balancing_refuses_a_matrix_that_is_not_finite():
    """Its sweeps would never end on a NaN (every comparison fails, so every row looks worth
    scaling): the public paths check their coefficients first, and the balancing itself too."""
    from sostiae_jax.plant import _balance

    a = np.array([[-1.0, np.nan], [1.0, 0.0]])
    with pytest.raises(ValueError, match="not finite"):
        _balance(a, np.ones(2), np.ones(2), 0.0)
