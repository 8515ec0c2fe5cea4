import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import sostiae_jax  # noqa: F401  (turns on float64)
from sostiae_jax.expr import PlantExpression, parse_expression, parse_plant_expression

jax.config.update("jax_enable_x64", True)  # again, in case the package's __init__ changes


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
    expr = parse_expression(text)  # the same, bit for bit, through the new API
    assert expr.parameters == ()
    for got, want in zip(expr.evaluate(), (got_num, got_den, got_delay), strict=True):
        np.testing.assert_array_equal(got, want)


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
        ("(" * 200 + "s" + ")" * 200, "nested too deeply"),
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


# --- parameters ---------------------------------------------------------------------------

VALUES = {"k": 2.5, "T": 3.0, "L": 0.4, "z": 0.7, "w": 1.3, "a": 0.8, "b": 2.2, "c": 1.7}

PARAMETRISED = [
    "k*exp(-L*s)/(T*s+1)",  # first order plus dead time
    "exp(-L*s)/(s+a)^2",  # delay and a squared factor
    "w^2/(s^2+2*z*w*s+w^2)",  # second-order pair
    "k*(s+a)*(s-b)/((s+c)(T s+1)^2)",  # product of factors, implicit products
    "(b*s+1)/(a*s^3+s^2+c*s+1)",  # leading denominator coefficient a parameter
    "k*exp(-s*L/T)/(T*s+1) - 2*exp(-s*L/T)/(s+a)",  # a sum with one shared parametric delay
    "(1-T*s/2)/(1+T*s/2)*exp(-0.5*s)*k/(s+1)^3",  # Pade, numbers and parameters mixed
    "1/(a*s+1)^-2 + 2k",  # a negative exponent of a parametric factor
    "-(-(k))/(-(-(-T*s-1)))",  # nested signs
]


_NAME = re.compile(r"[A-Za-z_]\w*")  # as the tokenizer reads names (2k is 2*k)


def _substituted(text):
    return _NAME.sub(lambda m: f"({VALUES[m[0]]!r})" if m[0] in VALUES else m[0], text)


def _names(text):
    return [name for name in VALUES if name in _NAME.findall(text)]


@pytest.mark.parametrize("text", PARAMETRISED)
def test_parameters_evaluate_like_substituted_numbers(text):
    expr = parse_expression(text, _names(text))
    values = {name: VALUES[name] for name in expr.declared}
    want = parse_plant_expression(_substituted(text))
    for xp in (np, jnp):
        num, den, delay = expr.evaluate(values, xp=xp)
        assert np.shape(delay) == ()
        np.testing.assert_allclose(np.asarray(num), want[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(np.asarray(den), want[1], rtol=1e-12, atol=1e-14)
        assert float(delay) == pytest.approx(want[2], rel=1e-12, abs=1e-15)
        assert isinstance(num, np.ndarray) == (xp is np)


def test_api_names_structure_and_immutability():
    expr = parse_expression("k*exp(-L*s)/(T*s+1)", ["k", "T", "L", "unused"])
    assert isinstance(expr, PlantExpression)
    assert expr.text == "k*exp(-L*s)/(T*s+1)"
    assert expr.parameters == ("k", "L", "T")  # order of first appearance
    assert expr.declared == ("k", "T", "L", "unused")
    with pytest.raises(AttributeError):
        expr.text = "1"  # type: ignore[misc]
    # a parse is cached and the same text gives an equal expression
    assert parse_expression(expr.text, ["k", "T", "L", "unused"]) == expr
    # the structure is symbolic: a cancellation in the parameters is exact, a value of 0 is not one
    num, den, _ = parse_expression("(a*s^2 + s + 1 - a*s^2)/(b*s+1)", ["a", "b"]).evaluate(
        {"a": 2.0, "b": 4.0}
    )
    assert num.tolist() == [0.25, 0.25] and den.tolist() == [1.0, 0.25]
    num, den, _ = parse_expression("(a*s+1)/(s+1)", ["a"]).evaluate({"a": 0.0})
    assert num.tolist() == [0.0, 1.0] and den.tolist() == [1.0, 1.0]  # same length for a = 0


def _numpy_scalar(expr, values, pick):
    return pick(*expr.evaluate(values))


@pytest.mark.parametrize(
    "text, pick",
    [
        ("k*exp(-L*s)/(T*s+1)^2", lambda num, den, delay: np.sum(den) + 3 * np.sum(num)),
        ("k*exp(-L*s/T)/(T*s+1)", lambda num, den, delay: delay),
        ("w^2/(s^2+2*z*w*s+w^2)*exp(-z*L*s)", lambda num, den, delay: np.sum(den) * delay),
        ("(b*s+1)/(a*s^3+s^2+c*s+1)", lambda num, den, delay: np.sum(den**2) + num[0]),
    ],
)
def test_jax_grad_matches_central_differences(text, pick):
    expr = parse_expression(text, _names(text))
    values = {name: VALUES[name] for name in expr.declared}

    def objective(point):
        return pick(*expr.evaluate(point, xp=jnp))

    grad = jax.grad(objective)({name: jnp.asarray(v) for name, v in values.items()})
    step = 1e-6
    for name, value in values.items():
        up = _numpy_scalar(expr, {**values, name: value + step}, pick)
        down = _numpy_scalar(expr, {**values, name: value - step}, pick)
        assert float(grad[name]) == pytest.approx((up - down) / (2 * step), rel=1e-6, abs=1e-8)
    assert float(jax.jit(objective)(values)) == pytest.approx(_numpy_scalar(expr, values, pick))


def test_jax_vmap_over_a_batch_of_values():
    expr = parse_expression("k*exp(-L*s)/(s^2+2*z*w*s+w^2)", ["k", "z", "w", "L"])
    rng = np.random.default_rng(0)
    batch = {name: rng.uniform(0.2, 2.0, size=7) for name in expr.declared}
    num, den, delay = jax.jit(jax.vmap(lambda values: expr.evaluate(values, xp=jnp)))(batch)
    assert num.shape == (7, 1) and den.shape == (7, 3) and delay.shape == (7,)
    for i in range(7):
        want = expr.evaluate({name: batch[name][i] for name in batch})
        np.testing.assert_allclose(num[i], want[0], rtol=1e-13)
        np.testing.assert_allclose(den[i], want[1], rtol=1e-13)
        assert float(delay[i]) == pytest.approx(want[2])


@pytest.mark.parametrize(
    "call, argument, fragment",
    [
        (lambda: parse_expression("k/(x*s+1)", ["k", "T", "L"]), "plant", "unknown name 'x'"),
        (lambda: parse_expression("1/(s+1)^k", ["k"]), "plant", "exponent 'k' is a parameter"),
        (lambda: parse_expression("1/(s+1)^(k)", ["k"]), "plant", "whole number"),
        (lambda: parse_expression("k", ["s"]), "parameters", "'s' is reserved"),
        (lambda: parse_expression("k", ["exp"]), "parameters", "'exp' is reserved"),
        (lambda: parse_expression("k", ["k", "T", "k"]), "parameters", "'k' is declared twice"),
        (lambda: parse_expression("k", ["2k"]), "parameters", "not a name"),
        (lambda: parse_expression("k", [7]), "parameters", "not a name"),
        (lambda: parse_expression("k", "k"), "parameters", "not the string"),
        (lambda: parse_expression("exp(-L*s)+exp(-T*s)", ["L", "T"]), "plant", "different exp"),
        (lambda: parse_expression("exp(-L*s^2)", ["L"]), "plant", "linear in s"),
        (lambda: parse_expression("exp(-L*s+L)", ["L"]), "plant", "no constant term"),
        (lambda: parse_expression("exp(-L*s/(s+1))", ["L"]), "plant", "linear in s"),
        (lambda: parse_expression("k*exp(2*s)", ["k"]), "plant", "dead time L >= 0"),
        (lambda: parse_expression("k/exp(-s)", ["k"]), "plant", "negative net delay"),
        (lambda: parse_expression("(k-k)*s", ["k"]), "plant", "identically zero"),
        (lambda: parse_expression("1/(k*s-s*k)", ["k"]), "plant", "division by zero"),
        (lambda: parse_expression("(s+a+b+c+d+e)^40", list("abcde")), "plant", "too many"),
        (lambda: parse_expression("(s+k)^30*(s+k)^31", ["k"]), "plant", "degree above"),
        (lambda: parse_expression("1e300*1e300*k", ["k"]), "plant", "non-finite"),
    ],
)
def test_bad_parameter_use_gives_one_line_errors(call, argument, fragment):
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    assert message.startswith(f"{argument}: ") and fragment in message and "\n" not in message


def test_unknown_name_lists_the_declared_parameters():
    with pytest.raises(ValueError) as info:
        parse_expression("k/(x*s+1)", ["k", "T", "L"])
    assert str(info.value) == (
        "plant: unknown name 'x'; the variable is s, the parameters are k, T, L (declare others)"
    )


FOPDT = parse_expression("k*exp(-L*s)/(T*s+1)", ["k", "T", "L"])


@pytest.mark.parametrize(
    "values, fragments",
    [
        ({"k": 1.0, "T": 2.0}, ["no value for 'L'"]),
        ({"k": 1.0}, ["no value for 'T', 'L'"]),
        ({"k": 1, "T": 2, "L": 0.1, "M": 3}, ["unknown name(s) 'M'"]),
        ({"k": 1, "T": 2, "M": 3}, ["no value for 'L'", "unknown name(s) 'M'"]),
        ({"k": 1.0, "T": 2.0, "L": -0.3}, ["negative dead time -0.3", "k=1, L=-0.3, T=2"]),
        ({"k": 1.0, "T": 0.0, "L": 0.3}, ["leading denominator coefficient is zero", "T=0"]),
        ({"k": np.inf, "T": 1.0, "L": 0.3}, ["not finite", "k=inf"]),
        ({"k": [1.0, 2.0], "T": 1.0, "L": 0.3}, ["'k' must be a scalar"]),
        ({"k": "one", "T": 1.0, "L": 0.3}, ["'k' must be a number"]),
        ([("k", 1.0)], ["mapping"]),
    ],
)
def test_bad_values_give_one_line_errors(values, fragments):
    with pytest.raises(ValueError) as info:
        FOPDT.evaluate(values)
    message = str(info.value)
    assert message.startswith("values: ") and "\n" not in message
    for fragment in fragments:
        assert fragment in message


def test_net_delay_and_unused_parameters_are_checked_numerically():
    expr = parse_expression("exp(-L*s)/exp(-M*s)", ["L", "M", "unused"])
    assert expr.evaluate({"L": 0.5, "M": 0.2, "unused": 1.0})[2] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="values: the expression has a negative net delay -0.1"):
        expr.evaluate({"L": 0.1, "M": 0.2, "unused": 1.0})
    with pytest.raises(ValueError, match="values: no value for 'unused'"):
        expr.evaluate({"L": 0.5, "M": 0.2})
    # the JAX path checks nothing (values are traced): the caller validates
    assert float(expr.evaluate({"L": 0.1, "M": 0.2, "unused": 1.0}, xp=jnp)[2]) < 0


@settings(max_examples=300, deadline=None)
@given(
    st.text(alphabet="s0123456789.+-*/^() exp_eaxiSkTL", max_size=60),
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
)
def test_fuzzed_parametric_strings_parse_or_raise_value_error(text, numbers):
    try:
        expr = parse_expression(text, ["k", "T", "L"])
    except ValueError as error:
        assert "\n" not in str(error)
        return
    assert set(expr.parameters) <= {"k", "T", "L"}
    values = dict(zip(("k", "T", "L"), numbers, strict=True))
    try:
        num, den, delay = expr.evaluate(values)
    except ValueError as error:
        assert str(error).startswith("values: ") and "\n" not in str(error)
        return
    assert np.all(np.isfinite(num)) and np.all(np.isfinite(den)) and delay >= 0
    assert den[0] == 1.0
    jnum, jden, jdelay = expr.evaluate(values, xp=jnp)
    assert jnum.shape == num.shape and jden.shape == den.shape
