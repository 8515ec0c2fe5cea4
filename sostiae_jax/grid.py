"""Time grids: the reporting grid (paper section 3.2) and the coarser search grid.

The reporting grid is ``t = 0:dt:T`` with ``T = 5 Ts`` and ``dt = 0.01 s``, except that a horizon
with fewer than 500 steps uses ``dt = T/500`` and one with more than 20000 uses ``dt = T/20000``.
With a dead time ``L`` the step is shortened to ``dt = L / ceil(L/dt)`` so that the delay is a
whole number of steps (the exact-delay kernel needs it); the ``dt`` used is always reported.
"""

from __future__ import annotations

import math
from typing import NamedTuple

__all__ = ["Grid", "reporting_grid", "search_grid", "PAPER_DT", "MIN_STEPS", "MAX_STEPS"]

PAPER_DT = 0.01
MIN_STEPS = 500
MAX_STEPS = 20000
#: Upper limit on steps after aligning the grid to a dead time (a very short delay against a
#: long horizon would otherwise need millions of steps).
MAX_DELAY_ALIGNED_STEPS = 50000


class Grid(NamedTuple):
    """A uniform grid ``t = 0, dt, ..., n_steps dt``; ``delay_steps`` = L/dt (0 if no delay)."""

    dt: float
    n_steps: int
    delay_steps: int

    @property
    def horizon(self) -> float:
        return self.dt * self.n_steps


def _align(dt: float, horizon: float, delay: float) -> Grid:
    if delay <= 0.0:
        return Grid(dt, max(1, int(math.floor(horizon / dt + 1e-9))), 0)
    delay_steps = max(1, int(math.ceil(delay / dt - 1e-9)))
    dt = delay / delay_steps
    n_steps = max(1, int(math.floor(horizon / dt + 1e-9)))
    if n_steps > MAX_DELAY_ALIGNED_STEPS:
        raise ValueError(
            f"delay={delay:g}: a dead time this short against a {horizon:g} s horizon needs "
            f"{n_steps} steps on a delay-aligned grid; drop it or fold it into the plant (Pade)"
        )
    return Grid(dt, n_steps, delay_steps)


def reporting_grid(horizon: float, delay: float = 0.0) -> Grid:
    """The grid every reported figure is computed on (see the module docstring).

    >>> reporting_grid(12.5)
    Grid(dt=0.01, n_steps=1250, delay_steps=0)
    >>> reporting_grid(1.0).dt
    0.002
    """
    dt = PAPER_DT
    if horizon / dt < MIN_STEPS:
        dt = horizon / MIN_STEPS
    elif horizon / dt > MAX_STEPS:
        dt = horizon / MAX_STEPS
    return _align(dt, horizon, delay)


def search_grid(horizon: float, steps: int, delay: float = 0.0) -> Grid:
    """A coarser grid of about ``steps`` steps over the horizon, used during the search only."""
    return _align(horizon / steps, horizon, delay)
