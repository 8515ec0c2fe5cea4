"""A small, safe parser for rational transfer-function expressions in ``s``.

``parse_plant_expression("exp(-0.5 s)/(s+1)^2")`` returns ``(num, den, delay)``. The grammar is
closed: numbers, the variable ``s``, ``+ - * /``, ``^`` or ``**`` with a small integer exponent,
parentheses, implicit multiplication (``2s``, ``(s+1)(s+2)``) and one function, ``exp(-L*s)``,
for an input dead time. Nothing is ever evaluated by Python (no ``eval``); the length, the exponents
and the degree are bounded so that no input can make the parser hang or allocate without limit.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

__all__ = ["parse_plant_expression", "MAX_EXPRESSION_LENGTH", "MAX_EXPONENT", "MAX_DEGREE"]

MAX_EXPRESSION_LENGTH = 500
MAX_EXPONENT = 40
MAX_DEGREE = 60

_TOKEN = re.compile(
    r"\s*(?:(?P<num>(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)|(?P<name>[A-Za-z_]\w*)"
    r"|(?P<op>\*\*|[-+*/^()]))"
)


@dataclass(frozen=True)
class _Rational:
    """num(s)/den(s) * exp(-delay s); coefficients highest power first."""

    num: np.ndarray
    den: np.ndarray
    delay: float = 0.0

    def _check(self) -> _Rational:
        if max(len(self.num), len(self.den)) - 1 > MAX_DEGREE:
            raise ValueError(
                f"plant: polynomial degree above {MAX_DEGREE}; simplify the expression"
            )
        if not (np.all(np.isfinite(self.num)) and np.all(np.isfinite(self.den))):
            raise ValueError("plant: the expression overflows to a non-finite coefficient")
        return self

    def __add__(self, other: _Rational) -> _Rational:
        if self.delay != other.delay:
            raise ValueError("plant: terms with different exp() delays cannot be added")
        num = np.polyadd(np.polymul(self.num, other.den), np.polymul(other.num, self.den))
        return _Rational(num, np.polymul(self.den, other.den), self.delay)._check()

    def __neg__(self) -> _Rational:
        return _Rational(-self.num, self.den, self.delay)

    def __mul__(self, other: _Rational) -> _Rational:
        return _Rational(
            np.polymul(self.num, other.num),
            np.polymul(self.den, other.den),
            self.delay + other.delay,
        )._check()

    def inverse(self) -> _Rational:
        if not np.any(self.num != 0.0):
            raise ValueError("plant: division by zero in the expression")
        return _Rational(self.den, self.num, -self.delay)

    def power(self, exponent: int) -> _Rational:
        if exponent < 0:
            return self.inverse().power(-exponent)
        result = _Rational(np.array([1.0]), np.array([1.0]))
        for _ in range(exponent):
            result = result * self
        return result

    @property
    def is_constant(self) -> bool:
        return len(np.trim_zeros(self.num, "f")) <= 1 and len(np.trim_zeros(self.den, "f")) <= 1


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


class _Parser:
    def __init__(self, tokens: list[tuple[str, str]]):
        self.tokens = tokens
        self.pos = 0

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

    def expression(self) -> _Rational:
        value = self.term()
        while (token := self.peek()) is not None and token[1] in "+-":
            self.take()
            other = self.term()
            value = value + (other if token[1] == "+" else -other)
        return value

    def _starts_factor(self) -> bool:
        token = self.peek()
        return token is not None and (token[0] in ("num", "name") or token[1] == "(")

    def term(self) -> _Rational:
        value = self.unary()
        while True:
            token = self.peek()
            if token is not None and token[1] in ("*", "/"):
                self.take()
                other = self.unary()
                value = value * (other if token[1] == "*" else other.inverse())
            elif self._starts_factor():  # implicit multiplication: 2s, (s+1)(s+2)
                value = value * self.power()
            else:
                return value

    def unary(self) -> _Rational:
        token = self.peek()
        if token is not None and token[1] in "+-":
            self.take()
            value = self.unary()
            return -value if token[1] == "-" else value
        return self.power()

    def power(self) -> _Rational:
        base = self.atom()
        token = self.peek()
        if token is not None and token[1] in ("^", "**"):
            self.take()
            sign = 1
            if (nxt := self.peek()) is not None and nxt[1] in "+-":
                self.take()
                sign = -1 if nxt[1] == "-" else 1
            kind, text = self.take()
            if kind != "num" or not re.fullmatch(r"\d+", text):
                raise ValueError("plant: an exponent must be a whole number, e.g. (s+1)^3")
            exponent = int(text)
            if exponent > MAX_EXPONENT:
                raise ValueError(f"plant: exponent {exponent} is above the limit {MAX_EXPONENT}")
            return base.power(sign * exponent)
        return base

    def atom(self) -> _Rational:
        kind, text = self.take()
        if kind == "num":
            number = float(text)
            if not math.isfinite(number):
                raise ValueError(f"plant: number {text!r} is not finite")
            return _Rational(np.array([number]), np.array([1.0]))
        if kind == "name":
            if text == "s":
                return _Rational(np.array([1.0, 0.0]), np.array([1.0]))
            if text == "exp":
                return self.delay_factor()
            raise ValueError(f"plant: unknown name {text!r}; the only variable is s (and exp())")
        if text == "(":
            value = self.expression()
            self.take(")")
            return value
        raise ValueError(f"plant: unexpected {text!r} in the expression")

    def delay_factor(self) -> _Rational:
        self.take("(")
        argument = self.expression()
        self.take(")")
        num = np.trim_zeros(argument.num, "f")
        den = np.trim_zeros(argument.den, "f")
        linear = len(den) == 1 and len(num) == 2 and num[1] == 0.0 and argument.delay == 0.0
        if not linear or num[0] / den[0] > 0.0:
            raise ValueError(
                "plant: exp() must hold -L*s with a dead time L >= 0, e.g. exp(-0.5*s)"
            )
        return _Rational(np.array([1.0]), np.array([1.0]), float(-num[0] / den[0]))


def parse_plant_expression(text: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Parse a transfer-function expression in ``s`` into ``(num, den, delay)``.

    Coefficients are float64, highest power first, with ``den`` monic. ``delay`` is the dead time
    in seconds from an ``exp(-L*s)`` factor (0 if none). Raises ``ValueError`` with a one-line
    message for anything else; the expression is parsed, never executed.

    >>> num, den, delay = parse_plant_expression("exp(-0.5*s)/(s+1)^2")
    >>> num.tolist(), den.tolist(), delay
    ([1.0], [1.0, 2.0, 1.0], 0.5)
    """
    if not isinstance(text, str):
        raise ValueError("plant: the expression must be a string such as '1/(s+1)^3'")
    if len(text) > MAX_EXPRESSION_LENGTH:
        raise ValueError(f"plant: expression longer than {MAX_EXPRESSION_LENGTH} characters")
    if not text.strip():
        raise ValueError("plant: the expression is empty; pass e.g. '1/(s+1)^3'")
    parser = _Parser(_tokenize(text))
    value = parser.expression()
    if parser.peek() is not None:
        raise ValueError(f"plant: unexpected {parser.peek()[1]!r} after the end of the expression")  # type: ignore[index]
    if value.delay < 0.0:
        raise ValueError(
            "plant: the expression has a negative net delay (exp(+L*s)); use exp(-L*s)"
        )
    num = np.trim_zeros(np.asarray(value.num, dtype=np.float64), "f")
    den = np.trim_zeros(np.asarray(value.den, dtype=np.float64), "f")
    if num.size == 0:
        raise ValueError("plant: the expression is identically zero")
    lead = den[0]
    return num / lead, den / lead, float(value.delay)
