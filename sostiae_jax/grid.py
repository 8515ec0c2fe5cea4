"""Time grids: the reporting grid (paper section 3.2) and the coarser search grid.

The reporting grid is ``t = 0:dt:T`` with ``T = 5 Ts`` and ``dt = 0.01 s``, except that a horizon
with fewer than 500 steps uses ``dt = T/500`` and one with more than 20000 uses ``dt = T/20000``.
With a dead time ``L`` the step is shortened to ``dt = L / ceil(L/dt)`` so that the delay is a
whole number of steps (the exact-delay kernel needs it); with a sampled controller of period
``h`` it is shortened to ``dt = h / ceil(h/dt)`` so that a period is a whole number of steps. The
``dt`` used is always reported.

The search grid has about ``search_steps`` steps over the horizon, finer where the plant has
dynamics that such a grid cannot see (:func:`resolving_step`): a lightly damped pole pair, an
unstable pole, a right-half-plane zero, a short dead time. Its step is then set by that time
scale, within a budget of :data:`MAX_SEARCH_STEPS` steps, so that the search and the reporting
grid agree on which basin of the objective is best (``benchmarks/README.md``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

__all__ = [
    "Grid",
    "reporting_grid",
    "search_grid",
    "resolving_step",
    "PAPER_DT",
    "MIN_STEPS",
    "MAX_STEPS",
    "MAX_SEARCH_STEPS",
]

PAPER_DT = 0.01
MIN_STEPS = 500
MAX_STEPS = 20000
#: Upper limit on steps after aligning the grid to a dead time (a very short delay against a
#: long horizon would otherwise need millions of steps).
MAX_DELAY_ALIGNED_STEPS = 50000
#: Most steps of a search grid refined by :func:`resolving_step`.
MAX_SEARCH_STEPS = 1500
#: Grid steps per time scale that the search grid resolves (see :func:`resolving_step`).
STEPS_PER_PERIOD = 16
STEPS_PER_TIME_CONSTANT = 6
STEPS_PER_DEAD_TIME = 4
#: Pole pairs with less damping than this count as lightly damped.
LIGHT_DAMPING = 0.3


class Grid(NamedTuple):
    """A uniform grid ``t = 0, dt, ..., n_steps dt``.

    ``delay_steps`` is the dead time in steps (0 if none); ``substeps`` the steps per period of
    a sampled controller (0 for a continuous one).
    """

    dt: float
    n_steps: int
    delay_steps: int = 0
    substeps: int = 0

    @property
    def horizon(self) -> float:
        return self.dt * self.n_steps

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.n_steps + 1) * self.dt


def _align(
    dt: float, horizon: float, delay: float, sample_time: float | None, finer: bool = True
) -> Grid:
    """Shorten ``dt`` so that a period and the dead time are whole numbers of steps (with
    ``finer=False``, to the nearest such step, which may be a little longer than ``dt``)."""

    def count(span: float) -> int:
        if finer:
            return max(1, int(math.ceil(span / dt - 1e-9)))
        return max(1, int(round(span / dt)))

    substeps = 0
    if sample_time:
        substeps = count(sample_time)
        dt = sample_time / substeps
    delay_steps = 0
    if delay > 0.0:
        if sample_time:
            delay_steps = int(round(delay / dt))
        else:
            delay_steps = count(delay)
            dt = delay / delay_steps
    n_steps = max(1, int(math.floor(horizon / dt + 1e-9)))
    if n_steps > MAX_DELAY_ALIGNED_STEPS:
        what = "sample_time" if sample_time else "delay"
        value = sample_time if sample_time else delay
        raise ValueError(
            f"{what}={value:g}: against a {horizon:g} s horizon this needs {n_steps} grid "
            f"steps (at most {MAX_DELAY_ALIGNED_STEPS}); "
            + (
                "use the continuous controller (leave sample_time out)"
                if sample_time
                else "drop the dead time or fold it into the plant (Pade)"
            )
        )
    return Grid(dt, n_steps, delay_steps, substeps)


def reporting_grid(horizon: float, delay: float = 0.0, sample_time: float | None = None) -> Grid:
    """The grid every reported figure is computed on (see the module docstring).

    >>> reporting_grid(12.5)
    Grid(dt=0.01, n_steps=1250, delay_steps=0, substeps=0)
    >>> reporting_grid(1.0).dt
    0.002
    """
    dt = PAPER_DT
    if horizon / dt < MIN_STEPS:
        dt = horizon / MIN_STEPS
    elif horizon / dt > MAX_STEPS:
        dt = horizon / MAX_STEPS
    return _align(dt, horizon, delay, sample_time)


def resolving_step(poles: np.ndarray, zeros: np.ndarray, delay: float) -> float:
    """The largest grid step that resolves the plant's fast, decisive dynamics (inf if none).

    A stable real pole needs no resolving (the zero-order-hold discretisation is exact for it),
    but a lightly damped pair (damping < :data:`LIGHT_DAMPING`) needs
    :data:`STEPS_PER_PERIOD` steps per period of its oscillation, an unstable pole or a
    right-half-plane zero :data:`STEPS_PER_TIME_CONSTANT` steps per time constant, and a dead
    time :data:`STEPS_PER_DEAD_TIME` steps.
    """
    step = math.inf
    for pole in np.asarray(poles, dtype=complex):
        magnitude = abs(pole)
        if magnitude == 0.0:
            continue
        if pole.real > 0.0:
            step = min(step, 1.0 / pole.real / STEPS_PER_TIME_CONSTANT)
        if abs(pole.imag) > 0.0 and -pole.real / magnitude < LIGHT_DAMPING:
            step = min(step, 2.0 * math.pi / abs(pole.imag) / STEPS_PER_PERIOD)
    for zero in np.asarray(zeros, dtype=complex):
        if zero.real > 0.0:
            step = min(step, 1.0 / zero.real / STEPS_PER_TIME_CONSTANT)
    if delay > 0.0:
        step = min(step, delay / STEPS_PER_DEAD_TIME)
    return step


def search_grid(
    horizon: float,
    steps: int,
    delay: float = 0.0,
    sample_time: float | None = None,
    resolve: float = math.inf,
) -> Grid:
    """A coarser grid of about ``steps`` steps over the horizon, used during the search only.

    ``resolve`` is a step that the plant needs (:func:`resolving_step`); the grid takes it
    where it is finer than ``horizon / steps``, within :data:`MAX_SEARCH_STEPS` steps (nor finer
    than the reporting grid). The step is then rounded to the nearest one that makes the dead
    time and the controller's period whole numbers of steps, which keeps the budget within a
    factor 1.5, unless the dead time or the period is itself shorter than ``horizon /
    MAX_SEARCH_STEPS`` (the grid cannot be coarser than they are).
    """
    dt = horizon / steps
    if resolve < dt:
        finest = max(horizon / max(MAX_SEARCH_STEPS, steps), reporting_grid(horizon).dt)
        dt = max(resolve, min(finest, dt))
    return _align(dt, horizon, delay, sample_time, finer=False)
