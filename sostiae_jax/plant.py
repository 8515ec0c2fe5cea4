"""Plants: validation at the door and a well-conditioned state-space realisation.

A :class:`Plant` is the user-layer description of ``G(s) e^{-L s}``: a SISO, proper, finite,
continuous-time transfer function with an optional input dead time ``L``. It is built once, in
NumPy float64, and realised in state space (controllable form, then diagonally balanced as
``scipy.linalg.matrix_balance`` balances, so that high orders stay well conditioned). The jitted
core only ever sees the realisation arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from .expr import parse_plant_expression

__all__ = ["Plant", "as_plant", "PlantLike"]

PlantLike = Any  # control.TransferFunction | control.StateSpace | (num, den) | str | Plant


def _coefficients(values: Any, name: str) -> np.ndarray:
    try:
        array = np.atleast_1d(np.asarray(values, dtype=np.float64)).ravel()
    except (TypeError, ValueError):
        raise ValueError(
            f"{name}: coefficients must be numbers, highest power first, e.g. [1, 3, 3, 1]"
        ) from None
    if array.size == 0:
        raise ValueError(f"{name}: empty polynomial; give coefficients, highest power first")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: coefficients must be finite (no NaN or inf)")
    trimmed = np.trim_zeros(array, "f")
    if trimmed.size == 0:
        raise ValueError(f"{name}: the polynomial is all zeros; give a non-zero polynomial")
    return trimmed


@dataclass(frozen=True)
class Plant:
    """A validated SISO plant ``G(s) e^{-delay s}``.

    Attributes:
      num, den: transfer-function coefficients, highest power first, ``den`` monic.
      delay: input dead time in seconds (>= 0).
      a, b, c, d: a balanced state-space realisation of ``G`` (without the delay);
        ``a`` is ``(n, n)``, ``b`` and ``c`` are ``(n,)``, ``d`` is a float.
      name: a label for tables and figures.
    """

    num: np.ndarray
    den: np.ndarray
    delay: float
    a: np.ndarray = field(repr=False)
    b: np.ndarray = field(repr=False)
    c: np.ndarray = field(repr=False)
    d: float = field(repr=False)
    name: str = ""

    @property
    def order(self) -> int:
        """Number of plant states ``n`` (degree of ``den``)."""
        return int(self.a.shape[0])

    @property
    def relative_degree(self) -> int:
        """``deg den - deg num``: 0 biproper, 1 or more strictly proper."""
        return len(self.den) - len(self.num)

    @property
    def markov1(self) -> float:
        """First Markov parameter ``c b`` (non-zero exactly when the relative degree is 1)."""
        return float(self.c @ self.b)

    def tf(self):
        """``G(s)`` without the dead time, as a ``control.TransferFunction``."""
        import control

        return control.tf(self.num.tolist(), self.den.tolist())

    def frequency_response(self, omega: np.ndarray) -> np.ndarray:
        """``G(j omega) e^{-j omega delay}`` (exact dead time), complex array like ``omega``."""
        s = 1j * np.asarray(omega, dtype=np.float64)
        return np.polyval(self.num, s) / np.polyval(self.den, s) * np.exp(-s * self.delay)

    def poles(self) -> np.ndarray:
        """Poles of ``G`` (roots of ``den``)."""
        return np.roots(self.den)

    def zeros(self) -> np.ndarray:
        """Zeros of ``G`` (roots of ``num``)."""
        return np.roots(self.num) if len(self.num) > 1 else np.zeros(0)

    def zoh(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """The zero-order-hold matrices ``(phi, gamma)`` of the realisation over ``h`` seconds
        (``x[k+1] = phi x[k] + gamma w[k]``), from one matrix exponential."""
        n = self.order
        augmented = np.zeros((n + 1, n + 1))
        augmented[:n, :n] = self.a
        augmented[:n, n] = self.b
        import scipy.linalg

        transition = scipy.linalg.expm(augmented * h)
        return transition[:n, :n], transition[:n, n]

    def sampled_frequency_response(self, h: float, omega: np.ndarray) -> np.ndarray:
        """``G_zoh(z) z^-m`` on ``z = e^{j omega h}``: the plant seen by a controller sampled
        every ``h`` seconds through a zero-order hold, with the dead time ``m h``."""
        phi, gamma = self.zoh(h)
        z = np.exp(1j * np.asarray(omega, dtype=np.float64) * h)
        eye = np.eye(self.order)
        solved = np.linalg.solve(
            z[:, None, None] * eye - phi, np.broadcast_to(gamma, z.shape + gamma.shape)[..., None]
        )
        value = solved[..., 0] @ self.c + self.d
        return value * z ** (-int(round(self.delay / h)))

    def label(self) -> str:
        """A readable ``num/den`` string with the delay, for tables."""
        if self.name:
            return self.name
        text = f"[{' '.join(f'{v:g}' for v in self.num)}]/[{' '.join(f'{v:g}' for v in self.den)}]"
        return text + (f"*exp(-{self.delay:g}s)" if self.delay else "")


def _control_if_imported():
    """python-control, if the caller has imported it (a control object can only come from a
    caller that did; the package does not import it at start-up, which costs a second)."""
    import sys

    return sys.modules.get("control")


Realisation = tuple[np.ndarray, np.ndarray, np.ndarray, float]


#: Leading numerator coefficients within this of zero (after dividing by ``den[0]``) are zero,
#: as in ``scipy.signal.normalize``.
NUMERATOR_ZERO = 1e-14


def _realise(num: np.ndarray, den: np.ndarray) -> Realisation:
    """A balanced realisation of ``num/den``: the controller canonical form of
    ``scipy.signal.tf2ss`` (the same matrices, built here: importing ``scipy.signal`` took
    1.1-1.4 s of a command-line run), balanced as ``scipy.linalg.matrix_balance`` balances
    (:func:`_balanced`)."""
    num = np.asarray(num, dtype=np.float64) / den[0]
    den = np.asarray(den, dtype=np.float64) / den[0]
    order = len(den) - 1
    padded = np.zeros(order + 1)
    padded[order + 1 - len(num) :] = num
    leading = np.cumprod(np.abs(padded) <= NUMERATOR_ZERO).astype(bool)
    padded[leading] = 0.0
    if order == 0:
        return np.zeros((0, 0)), np.zeros(0), np.zeros(0), float(padded[0])
    a = np.zeros((order, order))
    a[0] = -den[1:]
    a[1:, :-1] = np.eye(order - 1)
    b = np.zeros(order)
    b[0] = 1.0
    c = padded[1:] - padded[0] * den[1:]
    return _balance(a, b, c, padded[0])


def _balance(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: Any) -> Realisation:
    a = np.asarray(a, dtype=np.float64)
    if not np.all(np.isfinite(a)):  # (the balancing's sweeps would not end on a NaN)
        raise ValueError("plant: the realisation's state matrix is not finite")
    a_bal, factors = _balanced(a.shape[0], a.tobytes())
    scale = np.asarray(factors, dtype=np.float64)
    b_bal = np.ravel(b) / scale
    c_bal = np.ravel(c) * scale
    return (
        np.array(a_bal, dtype=np.float64).reshape(a.shape),
        b_bal.astype(np.float64),
        c_bal.astype(np.float64),
        float(np.ravel(d)[0]),
    )


_TINY = float(np.finfo(np.float64).tiny)
_SAFE_MIN = _TINY / float(np.finfo(np.float64).eps)  # LAPACK's dlamch('S') / dlamch('P')
_SAFE_MAX = 1.0 / _SAFE_MIN


@lru_cache(maxsize=1024)
def _balanced(order: int, data: bytes) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``scipy.linalg.matrix_balance(a, permute=False, separate=True)`` of the ``order x
    order`` matrix ``a`` (row-major float64 ``data``): ``(balanced a, scale)``, flattened.

    LAPACK's ``dgebal`` with ``job='S'`` (scaling only), step for step: for each row and
    column in turn, powers of two that bring the row's and column's 2-norms within a factor
    of two of each other, kept where they lower their sum by 5 % or more, sweeping until no
    scaling changes. Written here because importing ``scipy.linalg`` costs a command-line run
    0.12-0.19 s (the tests compare both, bit for bit, on thousands of matrices). Cached: a
    design grid realises the same plant for each of its specs.
    """
    rows = np.frombuffer(data, dtype=np.float64).reshape(order, order).tolist()
    scale = [1.0] * order
    small, large = 2.0 * _SAFE_MIN, 1.0 / (2.0 * _SAFE_MIN)
    changed = True
    while changed:
        changed = False
        for i in range(order):
            column = [row[i] for row in rows]
            c, r = math.hypot(*column), math.hypot(*rows[i])
            if c == 0.0 or r == 0.0:
                continue
            ca, ra = max(map(abs, column)), max(map(abs, rows[i]))
            f, g, total = 1.0, r / 2.0, c + r
            while c < g and max(f, c, ca) < large and min(r, g, ra) > small:
                f, c, ca, r, g, ra = 2.0 * f, 2.0 * c, 2.0 * ca, r / 2.0, g / 2.0, ra / 2.0
            g = c / 2.0
            while g >= r and max(r, ra) < large and min(f, c, g, ca) > small:
                f, c, g, ca, r, ra = f / 2.0, c / 2.0, g / 2.0, ca / 2.0, 2.0 * r, 2.0 * ra
            if c + r >= 0.95 * total:
                continue
            if f < 1.0 and scale[i] < 1.0 and f * scale[i] <= _SAFE_MIN:
                continue
            if f > 1.0 and scale[i] > 1.0 and scale[i] >= _SAFE_MAX / f:
                continue
            scale[i] *= f
            changed = True
            rows[i] = [x / f for x in rows[i]]
            for row in rows:
                row[i] *= f
    return tuple(x for row in rows for x in row), tuple(scale)


def _from_coefficients(num: Any, den: Any, delay: float, name: str) -> Plant:
    num_arr = _coefficients(num, "num")
    den_arr = _coefficients(den, "den")
    if len(num_arr) > len(den_arr):
        raise ValueError(
            f"plant: improper (numerator degree {len(num_arr) - 1} > denominator degree "
            f"{len(den_arr) - 1}); a physical plant needs deg num <= deg den"
        )
    if len(den_arr) == 1:
        raise ValueError("plant: a static gain has no dynamics to tune against; add a pole")
    lead = den_arr[0]
    with np.errstate(over="ignore"):
        num_arr, den_arr = num_arr / lead, den_arr / lead
    if not (np.all(np.isfinite(num_arr)) and np.all(np.isfinite(den_arr))):
        raise ValueError(
            f"plant: the coefficients overflow once divided by den's leading one ({lead:g}); "
            "scale num and den so that it is nearer 1"
        )
    a, b, c, d = _realise(num_arr, den_arr)
    return Plant(num_arr, den_arr, delay, a, b, c, d, name)


def _check_delay(delay: Any) -> float:
    try:
        value = float(delay)
    except (TypeError, ValueError):
        raise ValueError("delay: dead time must be a number of seconds >= 0") from None
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"delay={delay!r}: dead time must be a finite number of seconds >= 0")
    return value


def as_plant(plant: PlantLike, delay: float | None = None, name: str = "") -> Plant:
    """Validate and convert a user plant into a :class:`Plant`.

    Accepts a ``control.TransferFunction`` or SISO ``control.StateSpace`` (continuous time), a
    ``(num, den)`` pair of coefficient sequences (highest power first), an expression string in
    ``s`` such as ``"exp(-0.5*s)/(s+1)^2"`` (parsed safely, see :mod:`sostiae_jax.expr`), or a
    :class:`Plant`. ``delay`` is an input dead time in seconds, added to any in the expression.
    Open-loop unstable and integrating plants are allowed: the closed loop decides.

    Raises ``ValueError`` with a one-line message naming the argument and the fix.

    >>> p = as_plant(([1], [1, 3, 3, 1]), delay=0.5)
    >>> p.order, p.relative_degree, p.delay
    (3, 3, 0.5)
    """
    extra_delay = 0.0 if delay is None else _check_delay(delay)
    if isinstance(plant, Plant):
        if extra_delay == 0.0 and not name:
            return plant
        return Plant(
            plant.num,
            plant.den,
            plant.delay + extra_delay,
            plant.a,
            plant.b,
            plant.c,
            plant.d,
            name or plant.name,
        )
    if isinstance(plant, str):
        num, den, expr_delay = parse_plant_expression(plant)
        return _from_coefficients(num, den, expr_delay + extra_delay, name)
    control = _control_if_imported()
    if control is not None and isinstance(plant, control.StateSpace | control.TransferFunction):
        if not plant.isctime(strict=False) or (plant.dt not in (0, None)):
            raise ValueError("plant: only continuous-time systems are supported (dt = 0)")
        if plant.ninputs != 1 or plant.noutputs != 1:
            raise ValueError(
                f"plant: SISO systems only, got {plant.noutputs} outputs x {plant.ninputs} inputs;"
                " tune each channel separately"
            )
        if isinstance(plant, control.TransferFunction):
            return _from_coefficients(plant.num[0][0], plant.den[0][0], extra_delay, name)
        a = np.asarray(plant.A, dtype=np.float64)
        b, c, d = (np.asarray(m, dtype=np.float64) for m in (plant.B, plant.C, plant.D))
        if not all(np.all(np.isfinite(m)) for m in (a, b, c, d)):
            raise ValueError("plant: the state-space matrices must be finite (no NaN or inf)")
        if a.shape[0] == 0:
            raise ValueError("plant: a static gain has no dynamics to tune against; add a pole")
        tf = control.ss2tf(plant)
        num = np.trim_zeros(np.asarray(tf.num[0][0], dtype=np.float64), "f")
        den = np.asarray(tf.den[0][0], dtype=np.float64)
        if num.size == 0 or not np.any(np.abs(num) > 1e-14 * np.max(np.abs(den))):
            raise ValueError("plant: the transfer function is identically zero")
        a_bal, b_bal, c_bal, d_bal = _balance(a, b, c, d)
        return Plant(num / den[0], den / den[0], extra_delay, a_bal, b_bal, c_bal, d_bal, name)
    if isinstance(plant, Sequence) and len(plant) == 2:
        return _from_coefficients(plant[0], plant[1], extra_delay, name)
    raise ValueError(
        f"plant: cannot use a {type(plant).__name__}; pass a control.TransferFunction, a SISO "
        "control.StateSpace, a (num, den) pair or an expression such as '1/(s+1)^3'"
    )
