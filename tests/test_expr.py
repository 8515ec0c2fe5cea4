import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sostiae_jax import parse_plant_expression


@pytest.mark.parametrize(
    "text, num, den, delay",
    [
        ("1/(s+1)^3", [1], [1, 3, 3, 1], 0.0),
        ("1/(s+1)**2", [1], [1, 2, 1], 0.0),
        ("(1-0.5s)/((s+1)(s+2))", [-0.5, 1], [1, 3, 2], 0.0),
        ("2/(10*s+1)", [0.2], [1, 0.1], 0.0),
        ("exp(-0.5*s)/(s+1)^2", [1], [1, 2, 1], 0.5),
        ("exp(-s) * 3 / (s*(s+1))", [3], [1, 1, 0], 1.0),
        ("1/(s^2 + 0.2 s + 1)", [1], [1, 0.2, 1], 0.0),
        ("(s+1)/(s+1)^2 + 0", [1, 1], [1, 2, 1], 0.0),
    ],
)
def test_parses_rational_expressions(text, num, den, delay):
    got_num, got_den, got_delay = parse_plant_expression(text)
    np.testing.assert_allclose(got_num, num)
    np.testing.assert_allclose(got_den, den)
    assert got_delay == pytest.approx(delay)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("__import__('os')", "unexpected character"),
        ("os.system", "unexpected character"),
        ("sin(s)", "unknown name"),
        ("1/(x+1)", "unknown name"),
        ("1/(s+1)^1000", "exponent"),
        ("1/(s+1)^0.5", "whole number"),
        ("1/(s+1", "expected ')'"),
        ("", "empty"),
        ("1/0", "division by zero"),
        ("exp(s)/(s+1)", "dead time"),
        ("exp(-s)/(s+1) + 1/(s+2)", "different exp"),
        ("1/(s+1);", "unexpected character"),
        ("s" * 600, "longer than"),
        ("0*s/(s+1)", "identically zero"),
    ],
)
def test_bad_expressions_give_one_line_errors(text, fragment):
    with pytest.raises(ValueError, match="plant") as info:
        parse_plant_expression(text)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet="s0123456789.+-*/^() exp_eaxiS", max_size=60))
def test_fuzzed_strings_parse_or_raise_value_error(text):
    try:
        num, den, delay = parse_plant_expression(text)
    except ValueError:
        return
    assert np.all(np.isfinite(num)) and np.all(np.isfinite(den)) and delay >= 0
