"""The arithmetic behind :mod:`sostiae_jax.expr`: rational functions of ``s`` with a dead time.

Three layers, used by the parser: :class:`_Rational` (numbers only: sub-expressions without
parameters, in exactly the floating-point arithmetic of the original parser), :class:`_Symbolic`
(the structure of sub-expressions with parameters: polynomials whose coefficients are
polynomials in the parameters, expanded once when parsing, within the bounds
:data:`MAX_DEGREE` and :data:`MAX_EXPANSION`), and the evaluation tree (:class:`_Node` and its
kinds), evaluated on demand with NumPy or ``jax.numpy`` (traceable) for given parameter values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MAX_DEGREE = 60
MAX_EXPANSION = 250_000  # products of parameter monomials allowed while expanding one expression

# --- numbers only: sub-expressions without parameters (the original arithmetic) ----------------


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


# --- symbols: the structure of sub-expressions with parameters, decided once when parsing ------
# A coefficient is a polynomial in the parameters, {monomial: float} with no zero entries ({} is
# zero); a monomial is a sorted tuple of (parameter index, power). Parameters only ever multiply
# (a quotient keeps num and den apart), so powers stay positive and no monomial cancels to 1.

_Monomial = tuple[tuple[int, int], ...]
_Coefficient = dict[_Monomial, float]
_Ratio = tuple[_Coefficient, _Coefficient]  # a delay: numerator / denominator


class _Budget:
    """Counts monomial products so that no expression can make the expansion run away."""

    def __init__(self) -> None:
        self.left = MAX_EXPANSION

    def spend(self, count: int) -> None:
        self.left -= count
        if self.left < 0:
            raise ValueError(
                f"plant: the expression has too many parameter terms to expand (over "
                f"{MAX_EXPANSION} products); simplify it or substitute numbers"
            )


def _monomial_mul(a: _Monomial, b: _Monomial) -> _Monomial:
    if not a:
        return b
    if not b:
        return a
    powers = dict(a)
    for index, power in b:
        powers[index] = powers.get(index, 0) + power
    return tuple(sorted(powers.items()))


def _coefficient_add(a: _Coefficient, b: _Coefficient, sign: float = 1.0) -> _Coefficient:
    out = dict(a)
    for monomial, value in b.items():
        total = out.get(monomial, 0.0) + sign * value
        if total == 0.0:
            out.pop(monomial, None)
        else:
            out[monomial] = total
    return out


def _coefficient_mul(a: _Coefficient, b: _Coefficient, budget: _Budget) -> _Coefficient:
    budget.spend(len(a) * len(b))
    out: _Coefficient = {}
    for ma, va in a.items():
        for mb, vb in b.items():
            monomial = _monomial_mul(ma, mb)
            out[monomial] = out.get(monomial, 0.0) + va * vb
    return {monomial: value for monomial, value in out.items() if value != 0.0}


def _constant(value: float) -> _Coefficient:
    return {(): float(value)} if value != 0.0 else {}


def _polyadd(a: tuple[_Coefficient, ...], b: tuple[_Coefficient, ...]) -> tuple[_Coefficient, ...]:
    size = max(len(a), len(b))
    a = ({},) * (size - len(a)) + a
    b = ({},) * (size - len(b)) + b
    return tuple(_coefficient_add(x, y) for x, y in zip(a, b, strict=True))


def _polymul(
    a: tuple[_Coefficient, ...], b: tuple[_Coefficient, ...], budget: _Budget
) -> tuple[_Coefficient, ...]:
    out: list[_Coefficient] = [{} for _ in range(len(a) + len(b) - 1)]
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            if x and y:
                out[i + j] = _coefficient_add(out[i + j], _coefficient_mul(x, y, budget))
    return tuple(out)


def _ratio_add(a: _Ratio, b: _Ratio, budget: _Budget) -> _Ratio:
    if a[1] == b[1]:
        return _coefficient_add(a[0], b[0]), a[1]
    num = _coefficient_add(
        _coefficient_mul(a[0], b[1], budget), _coefficient_mul(b[0], a[1], budget)
    )
    return num, _coefficient_mul(a[1], b[1], budget)


def _ratio_equal(a: _Ratio, b: _Ratio, budget: _Budget) -> bool:
    if a[1] == b[1]:
        return a[0] == b[0]
    cross = _coefficient_mul(a[0], b[1], budget)
    return not _coefficient_add(cross, _coefficient_mul(b[0], a[1], budget), -1.0)


def _ratio_value(ratio: _Ratio) -> float | None:
    """The value of a delay that involves no parameter, else None."""
    num, den = ratio
    if not den or any(num.keys() - {()}) or any(den.keys() - {()}):
        return None
    return num.get((), 0.0) / den[()]


def _leading_zeros(poly: tuple[_Coefficient, ...]) -> int:
    return next((i for i, c in enumerate(poly) if c), len(poly))


@dataclass(frozen=True, eq=False)
class _Symbolic:
    """num(s)/den(s) * exp(-delay s) with coefficients polynomial in the parameters."""

    num: tuple[_Coefficient, ...]
    den: tuple[_Coefficient, ...]
    delay: _Ratio

    @staticmethod
    def of(value: _Rational | _Symbolic) -> _Symbolic:
        if isinstance(value, _Symbolic):
            return value
        return _Symbolic(
            tuple(_constant(c) for c in value.num),
            tuple(_constant(c) for c in value.den),
            (_constant(value.delay), {(): 1.0}),
        )

    def _check(self) -> _Symbolic:
        if max(len(self.num), len(self.den)) - 1 > MAX_DEGREE:
            raise ValueError(
                f"plant: polynomial degree above {MAX_DEGREE}; simplify the expression"
            )
        for coefficient in (*self.num, *self.den, *self.delay):
            if not all(math.isfinite(value) for value in coefficient.values()):
                raise ValueError("plant: the expression overflows to a non-finite coefficient")
        return self

    def add(self, other: _Symbolic, budget: _Budget) -> _Symbolic:
        if not _ratio_equal(self.delay, other.delay, budget):
            raise ValueError("plant: terms with different exp() delays cannot be added")
        num = _polyadd(_polymul(self.num, other.den, budget), _polymul(other.num, self.den, budget))
        return _Symbolic(num, _polymul(self.den, other.den, budget), self.delay)._check()

    def neg(self) -> _Symbolic:
        num = tuple({m: -v for m, v in c.items()} for c in self.num)
        return _Symbolic(num, self.den, self.delay)

    def mul(self, other: _Symbolic, budget: _Budget) -> _Symbolic:
        return _Symbolic(
            _polymul(self.num, other.num, budget),
            _polymul(self.den, other.den, budget),
            _ratio_add(self.delay, other.delay, budget),
        )._check()

    def inverse(self) -> _Symbolic:
        if not any(self.num):
            raise ValueError("plant: division by zero in the expression")
        return _Symbolic(
            self.den, self.num, ({m: -v for m, v in self.delay[0].items()}, self.delay[1])
        )


# --- the tree, evaluated on demand with numpy or jax.numpy -----------------------------------


class _Evaluation:
    """One evaluation: the array module, the parameter values, the exp() delays met (NumPy)."""

    def __init__(self, xp: Any, values: Mapping[str, Any]):
        self.xp = xp
        self.values = values
        self.checked = xp is np
        self.delays: list[Any] = []

    def polymul(self, a: Any, b: Any) -> Any:
        if a.shape[0] == 1 or b.shape[0] == 1:
            return a * b  # a constant factor: a plain (broadcast) product
        if self.checked:
            return np.convolve(a, b)
        return self.xp.convolve(a, b, precision="highest")

    def polyadd(self, a: Any, b: Any) -> Any:
        gap = a.shape[0] - b.shape[0]
        if gap == 0:
            return a + b
        if gap < 0:
            a, b, gap = b, a, -gap
        return a + self.xp.concatenate((self.xp.zeros(gap, dtype=b.dtype), b))


_Array3 = tuple[Any, Any, Any]


class _Node:
    def eval(self, ev: _Evaluation) -> _Array3:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class _Const(_Node):
    num: tuple[float, ...]
    den: tuple[float, ...]
    delay: float
    arrays: tuple[np.ndarray, np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        arrays = np.array(self.num, dtype=float), np.array(self.den, dtype=float)
        for array in arrays:
            array.flags.writeable = False
        object.__setattr__(self, "arrays", arrays)

    @staticmethod
    def of(value: _Rational) -> _Const:
        return _Const(tuple(map(float, value.num)), tuple(map(float, value.den)), value.delay)

    def eval(self, ev: _Evaluation) -> _Array3:
        num, den = self.arrays
        if ev.checked:
            return num, den, self.delay
        return ev.xp.asarray(num), ev.xp.asarray(den), self.delay


@dataclass(frozen=True)
class _Param(_Node):
    name: str

    def eval(self, ev: _Evaluation) -> _Array3:
        return ev.xp.reshape(ev.values[self.name], (1,)), ev.xp.ones(1, dtype=float), 0.0


@dataclass(frozen=True)
class _Add(_Node):
    left: _Node
    right: _Node

    def eval(self, ev: _Evaluation) -> _Array3:
        (an, ad, delay), (bn, bd, _) = self.left.eval(ev), self.right.eval(ev)
        num = ev.polyadd(ev.polymul(an, bd), ev.polymul(bn, ad))
        return num, ev.polymul(ad, bd), delay


@dataclass(frozen=True)
class _Neg(_Node):
    operand: _Node

    def eval(self, ev: _Evaluation) -> _Array3:
        num, den, delay = self.operand.eval(ev)
        return -num, den, delay


@dataclass(frozen=True)
class _Mul(_Node):
    left: _Node
    right: _Node

    def eval(self, ev: _Evaluation) -> _Array3:
        (an, ad, a_delay), (bn, bd, b_delay) = self.left.eval(ev), self.right.eval(ev)
        return ev.polymul(an, bn), ev.polymul(ad, bd), a_delay + b_delay


@dataclass(frozen=True)
class _Inv(_Node):
    operand: _Node

    def eval(self, ev: _Evaluation) -> _Array3:
        num, den, delay = self.operand.eval(ev)
        return den, num, -delay


@dataclass(frozen=True)
class _Pow(_Node):
    base: _Node
    exponent: int  # >= 2; negative exponents are an _Inv below, 0 and 1 never make a node

    def eval(self, ev: _Evaluation) -> _Array3:
        base_num, base_den, base_delay = self.base.eval(ev)
        num, den = base_num, base_den
        for _ in range(self.exponent - 1):
            num, den = ev.polymul(num, base_num), ev.polymul(den, base_den)
        return num, den, base_delay * self.exponent


@dataclass(frozen=True)
class _Exp(_Node):
    argument: _Node  # structurally c*s with c free of s; the delay is -c

    def eval(self, ev: _Evaluation) -> _Array3:
        num, den, _ = self.argument.eval(ev)
        delay = -num[-2] / den[-1]
        ev.delays.append(delay)
        return ev.xp.ones(1, dtype=float), ev.xp.ones(1, dtype=float), delay
