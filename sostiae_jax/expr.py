"""A small, safe parser for rational transfer-function expressions in ``s``, with parameters.

``parse_plant_expression("exp(-0.5 s)/(s+1)^2")`` returns ``(num, den, delay)``. The grammar is
closed: numbers, the variable ``s``, ``+ - * /``, ``^`` or ``**`` with a small integer exponent,
parentheses, implicit multiplication (``2s``, ``(s+1)(s+2)``) and one function, ``exp(-L*s)``,
for an input dead time. Nothing is ever evaluated by Python (no ``eval``); the length, the exponents
and the degree are bounded so that no input can make the parser hang or allocate without limit.

``parse_expression("k*exp(-L*s)/(T*s+1)", ["k", "T", "L"])`` also allows declared scalar
*parameters* wherever a number may stand (not in exponents) and returns a :class:`PlantExpression`:
an immutable tree, parsed once, whose :meth:`~PlantExpression.evaluate` gives ``(num, den, delay)``
for given parameter values with NumPy, or with ``jax.numpy`` as a traceable (``jit``, ``vmap``,
``grad``) function of the values. The polynomial structure (the degrees) is decided symbolically
when parsing, treating parameters as independent non-zero symbols, so every evaluation returns
arrays of the same length; sub-expressions without parameters are folded into constants with the
same floating-point arithmetic as :func:`parse_plant_expression`.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from .polynomials import (  # the arithmetic behind the tree
    MAX_DEGREE,
    MAX_EXPANSION,
    _Add,
    _Budget,
    _Coefficient,
    _Const,
    _constant,
    _Evaluation,
    _Exp,
    _Inv,
    _leading_zeros,
    _Mul,
    _Neg,
    _Node,
    _Param,
    _Pow,
    _Ratio,
    _ratio_value,
    _Rational,
    _Symbolic,
)

__all__ = [
    "parse_plant_expression",
    "parse_expression",
    "PlantExpression",
    "MAX_EXPRESSION_LENGTH",
    "MAX_EXPONENT",
    "MAX_DEGREE",
    "MAX_EXPANSION",
]

MAX_EXPRESSION_LENGTH = 500
MAX_EXPONENT = 40

_TOKEN = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<name>[A-Za-z_]\w*)"
    r"|(?P<op>\*\*|[-+*/^()]))"
)
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_RESERVED = ("s", "exp")
_NO_VALUES: Mapping[str, Any] = MappingProxyType({})


# --- tokens and grammar -----------------------------------------------------------------------


def _tokenize(text: str) -> list[tuple[str, str]]:
    tokens: list[tuple[str, str]] = []
    pos = 0
    text = text.rstrip()
    while pos < len(text):
        match = _TOKEN.match(text, pos)
        if match is None or match.end() == pos:
            raise ValueError(
                f"plant: unexpected character {text[pos:].lstrip()[:1]!r} at position {pos}; "
                "use numbers, s, + - * / ^, parentheses and exp(-L*s)"
            )
        kind = match.lastgroup
        assert kind is not None
        tokens.append((kind, match.group(kind)))
        pos = match.end()
    return tokens


@dataclass(frozen=True, eq=False)
class _Item:
    """A parsed sub-expression: a constant (node None) or a tree node with its structure."""

    value: _Rational | _Symbolic
    node: _Node | None = None

    def tree(self) -> _Node:
        if self.node is not None:
            return self.node
        assert isinstance(self.value, _Rational)
        return _Const.of(self.value)


def _one() -> _Item:
    return _Item(_Rational(np.array([1.0]), np.array([1.0])))


class _Parser:
    def __init__(self, tokens: list[tuple[str, str]], declared: tuple[str, ...] = ()):
        self.tokens = tokens
        self.pos = 0
        self.declared = declared
        self.used: list[str] = []
        self.budget = _Budget()

    # arithmetic on items: numbers fold as before, anything with a parameter builds a node

    def add(self, a: _Item, b: _Item) -> _Item:
        if isinstance(a.value, _Rational) and isinstance(b.value, _Rational):
            return _Item(a.value + b.value)
        value = _Symbolic.of(a.value).add(_Symbolic.of(b.value), self.budget)
        return _Item(value, _Add(a.tree(), b.tree()))

    def neg(self, a: _Item) -> _Item:
        if isinstance(a.value, _Rational):
            return _Item(-a.value)
        node = a.tree()
        return _Item(a.value.neg(), node.operand if isinstance(node, _Neg) else _Neg(node))

    def mul(self, a: _Item, b: _Item) -> _Item:
        if isinstance(a.value, _Rational) and isinstance(b.value, _Rational):
            return _Item(a.value * b.value)
        value = _Symbolic.of(a.value).mul(_Symbolic.of(b.value), self.budget)
        return _Item(value, _Mul(a.tree(), b.tree()))

    def inverse(self, a: _Item) -> _Item:
        if isinstance(a.value, _Rational):
            return _Item(a.value.inverse())
        node = a.tree()
        return _Item(a.value.inverse(), node.operand if isinstance(node, _Inv) else _Inv(node))

    def raise_to(self, a: _Item, exponent: int) -> _Item:
        if isinstance(a.value, _Rational):
            return _Item(a.value.power(exponent))
        if exponent < 0:
            return self.raise_to(self.inverse(a), -exponent)
        if exponent == 0:
            return _one()
        value = a.value
        for _ in range(exponent - 1):
            value = value.mul(a.value, self.budget)
        return _Item(value, _Pow(a.tree(), exponent) if exponent > 1 else a.tree())

    # the grammar (recursive descent)

    def peek(self) -> tuple[str, str] | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def take(self, value: str | None = None) -> tuple[str, str]:
        token = self.peek()
        if token is None or (value is not None and token[1] != value):
            want = f"{value!r}" if value else "a term"
            got = "the end" if token is None else repr(token[1])
            raise ValueError(f"plant: expected {want} but found {got} in the expression")
        self.pos += 1
        return token

    def expression(self) -> _Item:
        value = self.term()
        while (token := self.peek()) is not None and token[1] in "+-":
            self.take()
            other = self.term()
            value = self.add(value, other if token[1] == "+" else self.neg(other))
        return value

    def _starts_factor(self) -> bool:
        token = self.peek()
        return token is not None and (token[0] in ("num", "name") or token[1] == "(")

    def term(self) -> _Item:
        value = self.unary()
        while True:
            token = self.peek()
            if token is not None and token[1] in ("*", "/"):
                self.take()
                other = self.unary()
                value = self.mul(value, other if token[1] == "*" else self.inverse(other))
            elif self._starts_factor():  # implicit multiplication: 2s, (s+1)(s+2)
                value = self.mul(value, self.power())
            else:
                return value

    def unary(self) -> _Item:
        token = self.peek()
        if token is not None and token[1] in "+-":
            self.take()
            value = self.unary()
            return self.neg(value) if token[1] == "-" else value
        return self.power()

    def power(self) -> _Item:
        base = self.atom()
        token = self.peek()
        if token is not None and token[1] in ("^", "**"):
            self.take()
            sign = 1
            if (nxt := self.peek()) is not None and nxt[1] in "+-":
                self.take()
                sign = -1 if nxt[1] == "-" else 1
            kind, text = self.take()
            if kind == "name" and text in self.declared:
                raise ValueError(
                    f"plant: exponent {text!r} is a parameter; an exponent must be a whole "
                    "number, e.g. (s+1)^3"
                )
            if kind != "num" or not re.fullmatch(r"\d+", text):
                raise ValueError("plant: an exponent must be a whole number, e.g. (s+1)^3")
            exponent = int(text)
            if exponent > MAX_EXPONENT:
                raise ValueError(f"plant: exponent {exponent} is above the limit {MAX_EXPONENT}")
            return self.raise_to(base, sign * exponent)
        return base

    def atom(self) -> _Item:
        kind, text = self.take()
        if kind == "num":
            number = float(text)
            if not math.isfinite(number):
                raise ValueError(f"plant: number {text!r} is not finite")
            return _Item(_Rational(np.array([number]), np.array([1.0])))
        if kind == "name":
            if text == "s":
                return _Item(_Rational(np.array([1.0, 0.0]), np.array([1.0])))
            if text == "exp":
                return self.delay_factor()
            if text in self.declared:
                if text not in self.used:
                    self.used.append(text)
                symbol: _Coefficient = {((self.declared.index(text), 1),): 1.0}
                return _Item(_Symbolic((symbol,), ({(): 1.0},), ({}, {(): 1.0})), _Param(text))
            if not self.declared:
                raise ValueError(
                    f"plant: unknown name {text!r}; the only variable is s (and exp())"
                )
            names = ", ".join(self.declared)
            which = "parameter is" if len(self.declared) == 1 else "parameters are"
            raise ValueError(
                f"plant: unknown name {text!r}; the variable is s, the {which} {names} "
                "(declare others)"
            )
        if text == "(":
            value = self.expression()
            self.take(")")
            return value
        raise ValueError(f"plant: unexpected {text!r} in the expression")

    def delay_factor(self) -> _Item:
        self.take("(")
        argument = self.expression()
        self.take(")")
        bad = "plant: exp() must hold -L*s with a dead time L >= 0, e.g. exp(-0.5*s)"
        if isinstance(argument.value, _Rational):
            value = argument.value
            num = np.trim_zeros(value.num, "f")
            den = np.trim_zeros(value.den, "f")
            linear = len(den) == 1 and len(num) == 2 and num[1] == 0.0 and value.delay == 0.0
            if not linear or num[0] / den[0] > 0.0:
                raise ValueError(bad)
            return _Item(_Rational(np.array([1.0]), np.array([1.0]), float(-num[0] / den[0])))
        sym = argument.value
        num_s = sym.num[_leading_zeros(sym.num) :]
        den_s = sym.den[_leading_zeros(sym.den) :]
        linear = len(den_s) == 1 and len(num_s) == 2 and not num_s[1] and not sym.delay[0]
        if not linear:
            raise ValueError(bad.replace("-L*s", "-L*s (linear in s, no constant term)"))
        delay: _Ratio = ({m: -v for m, v in num_s[0].items()}, den_s[0])
        known = _ratio_value(delay)
        if known is not None and known < 0.0:
            raise ValueError(bad)
        one = (_constant(1.0),)
        return _Item(_Symbolic(one, one, delay), _Exp(argument.tree()))


# --- the public API ---------------------------------------------------------------------------


def _describe(values: Mapping[str, Any], names: Sequence[str]) -> str:
    return ", ".join(f"{name}={float(values[name]):.6g}" for name in names) or "no parameters"


@dataclass(frozen=True)
class PlantExpression:
    """A parsed expression: an immutable tree of the closed grammar, evaluated on demand.

    ``text`` is the expression, ``parameters`` the parameter names it uses, in order of first
    appearance, and ``declared`` all the names it was parsed with (a value is needed for each).
    Made by :func:`parse_expression`; the structure (degrees) is fixed when parsing.
    """

    text: str
    parameters: tuple[str, ...]
    declared: tuple[str, ...]
    _root: _Node = field(repr=False)
    _num_skip: int = field(repr=False)  # structurally zero leading coefficients, dropped
    _den_skip: int = field(repr=False)

    def _values(self, values: Mapping[str, Any], xp: Any) -> dict[str, Any]:
        if not isinstance(values, Mapping):
            raise ValueError("values: pass a mapping from parameter name to value, e.g. {'k': 2}")
        missing = [name for name in self.declared if name not in values]
        extra = [key for key in values if key not in self.declared]
        if missing or extra:
            problems = []
            if missing:
                problems.append("no value for " + ", ".join(map(repr, missing)))
            if extra:
                problems.append("unknown name(s) " + ", ".join(map(repr, extra)))
            declared = ", ".join(self.declared) or "none"
            raise ValueError(f"values: {'; '.join(problems)} (the parameters are {declared})")
        out: dict[str, Any] = {}
        for name in self.parameters:
            try:
                value = xp.asarray(values[name], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(
                    f"values: parameter {name!r} must be a number, got {values[name]!r:.40}"
                ) from None
            if value.ndim != 0:
                raise ValueError(
                    f"values: parameter {name!r} must be a scalar, got shape {value.shape}"
                    " (use jax.vmap for a batch)"
                )
            out[name] = value
        return out

    def evaluate(
        self, values: Mapping[str, Any] = _NO_VALUES, xp: Any = np
    ) -> tuple[Any, Any, Any]:
        """Evaluate the expression for the given parameter values into ``(num, den, delay)``.

        ``values`` maps every declared parameter name to a scalar (a float, a 0-d array or a JAX
        tracer). ``xp`` is ``numpy`` (the default) or ``jax.numpy``. ``num`` and ``den`` are 1-D
        coefficient arrays, highest power first, ``den`` monic (divided by its leading
        coefficient), with lengths fixed by the expression; ``delay`` is the dead time of the
        ``exp(-L*s)`` factors (a float with NumPy, a 0-d array with ``jax.numpy``).

        With NumPy the values are checked: a negative dead time in an ``exp()`` or overall, a
        zero leading denominator coefficient or a non-finite result raise a one-line
        ``ValueError`` naming the values. With ``jax.numpy`` the result is a traceable,
        differentiable function of the values (``jax.jit``, ``jax.vmap``, ``jax.grad``) and
        nothing is checked, as the values are traced: the caller validates them (e.g. with one
        NumPy evaluation, or by keeping ``L >= 0`` and the leading coefficient away from 0).

        >>> expr = parse_expression("k*exp(-L*s)/(T*s+1)", ["k", "T", "L"])
        >>> expr.parameters
        ('k', 'L', 'T')
        >>> num, den, delay = expr.evaluate({"k": 2.0, "T": 4.0, "L": 0.5})
        >>> num.tolist(), den.tolist(), delay
        ([0.5], [1.0, 0.25], 0.5)
        """
        given = self._values(values, xp)
        ev = _Evaluation(xp, given)
        if not ev.checked:
            num, den, delay = self._root.eval(ev)
            num, den = num[self._num_skip :], den[self._den_skip :]
            lead = den[0]
            return num / lead, den / lead, xp.asarray(delay, dtype=float)
        with np.errstate(all="ignore"):
            num, den, delay = self._root.eval(ev)
            num, den = num[self._num_skip :], den[self._den_skip :]
            lead = den[0]
            num, den = num / lead, den / lead
        if not self.parameters:
            return num, den, float(delay)
        where = _describe(given, self.parameters)
        for dead_time in ev.delays:
            if not dead_time >= 0.0:
                raise ValueError(
                    f"values: exp() has a negative dead time {float(dead_time):.6g} for {where};"
                    " exp(-L*s) needs L >= 0"
                )
        if not delay >= 0.0:
            raise ValueError(
                f"values: the expression has a negative net delay {float(delay):.6g} for {where}"
            )
        if lead == 0.0:
            raise ValueError(f"values: the leading denominator coefficient is zero for {where}")
        if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
            raise ValueError(f"values: the coefficients are not finite for {where}")
        return num, den, float(delay)


def _check_parameters(parameters: Sequence[str]) -> tuple[str, ...]:
    if isinstance(parameters, str):
        raise ValueError(
            f"parameters: pass a sequence of names such as ('k', 'T'), not the string "
            f"{parameters!r:.40}"
        )
    try:
        names = tuple(parameters)
    except TypeError:
        raise ValueError("parameters: pass a sequence of names such as ('k', 'T')") from None
    for position, name in enumerate(names):
        if not isinstance(name, str) or not _IDENTIFIER.fullmatch(name):
            raise ValueError(
                f"parameters: {name!r:.40} is not a name; use identifiers such as 'k' or 'T1'"
            )
        if name in _RESERVED:
            raise ValueError(f"parameters: {name!r} is reserved")
        if name in names[:position]:
            raise ValueError(f"parameters: {name!r} is declared twice")
    return names


def parse_expression(text: str, parameters: Sequence[str] = ()) -> PlantExpression:
    """Parse a transfer-function expression in ``s`` with named parameters, once.

    ``parameters`` are the names (identifiers other than ``s`` and ``exp``, no repeats) that may
    stand for scalars anywhere a number may, e.g. ``"k*exp(-L*s)/(T*s+1)"`` or
    ``"w^2/(s^2+2*z*w*s+w^2)"``; exponents stay whole-number literals. ``exp()`` must hold
    ``-L*s``: linear in ``s`` with no constant term, the delay being minus the coefficient of
    ``s`` (its sign is checked now if it involves no parameter, else by a NumPy evaluation).
    Returns a :class:`PlantExpression`; raises ``ValueError`` with a one-line message naming the
    argument (``plant:`` or ``parameters:``) for anything else. The result is cached by text and
    names.

    >>> parse_expression("k/(T*s+1)^2", ["k", "T"]).evaluate({"k": 3.0, "T": 0.5})[1].tolist()
    [1.0, 4.0, 4.0]
    """
    names = _check_parameters(parameters)
    if not isinstance(text, str):
        raise ValueError("plant: the expression must be a string such as '1/(s+1)^3'")
    return _parse(text, names)


@functools.lru_cache(maxsize=512)
def _parse(text: str, names: tuple[str, ...]) -> PlantExpression:
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise ValueError(f"plant: expression longer than {MAX_EXPRESSION_LENGTH} characters")
    if not text.strip():
        raise ValueError("plant: the expression is empty; pass e.g. '1/(s+1)^3'")
    parser = _Parser(_tokenize(text), names)
    try:
        item = parser.expression()
    except RecursionError:
        raise ValueError("plant: the expression is nested too deeply; simplify it") from None
    if parser.peek() is not None:
        raise ValueError(f"plant: unexpected {parser.peek()[1]!r} after the end of the expression")  # type: ignore[index]
    value = item.value
    if isinstance(value, _Rational):
        if value.delay < 0.0:
            raise ValueError(
                "plant: the expression has a negative net delay (exp(+L*s)); use exp(-L*s)"
            )
        num = np.trim_zeros(np.asarray(value.num, dtype=np.float64), "f")
        den = np.trim_zeros(np.asarray(value.den, dtype=np.float64), "f")
        if num.size == 0:
            raise ValueError("plant: the expression is identically zero")
        num_skip, den_skip = len(value.num) - num.size, len(value.den) - den.size
    else:
        known = _ratio_value(value.delay)
        if known is not None and known < 0.0:
            raise ValueError(
                "plant: the expression has a negative net delay (exp(+L*s)); use exp(-L*s)"
            )
        num_skip, den_skip = _leading_zeros(value.num), _leading_zeros(value.den)
        if num_skip == len(value.num):
            raise ValueError("plant: the expression is identically zero")
        if den_skip == len(value.den):
            raise ValueError("plant: division by zero in the expression")
    return PlantExpression(text, tuple(parser.used), names, item.tree(), num_skip, den_skip)


def parse_plant_expression(text: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Parse a transfer-function expression in ``s`` into ``(num, den, delay)``.

    Coefficients are float64, highest power first, with ``den`` monic. ``delay`` is the dead time
    in seconds from an ``exp(-L*s)`` factor (0 if none). Raises ``ValueError`` with a one-line
    message for anything else; the expression is parsed, never executed.

    >>> num, den, delay = parse_plant_expression("exp(-0.5*s)/(s+1)^2")
    >>> num.tolist(), den.tolist(), delay
    ([1.0], [1.0, 2.0, 1.0], 0.5)
    """
    num, den, delay = parse_expression(text).evaluate()
    return num, den, delay
