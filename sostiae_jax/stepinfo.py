"""MATLAB ``stepinfo`` figures of a batch of sampled step responses, without NaN.

:func:`step_info` gives, for ``B`` responses at once, the figures of ``control.step_info`` (which
follows MATLAB's ``stepinfo`` on the samples, without MATLAB's interpolation between them):

- ``rise_time``: from the first sample with ``sgn(yf) (y - lo yf) >= 0`` to the first sample
  with ``sgn(yf) (y - hi yf) >= 0`` (``(lo, hi) = rise_limits``, default 10 % and 90 %);
- ``settling_time``: the time of the sample after the last one with
  ``|y / yf - 1| >= settling_threshold`` (the first sample if none is outside the band);
- ``overshoot`` (%): ``|100 (|max(sgn(yf) y)| - |yf|) / yf|`` when positive, else 0;
- ``undershoot`` (%): ``-100 y_u / yf`` at the sample ``y_u`` that minimises ``sgn(yf) y``,
  when ``sgn(yf) y_u < 0``, else 0;
- ``peak`` and ``peak_time``: ``max |y|`` and the time of its first sample.

Where ``control.step_info`` would raise or give NaN, these give ``inf`` (never NaN):

- the response never reaches a rise limit within the horizon (``control`` raises
  ``IndexError``): ``rise_time = inf``;
- the response is still outside the band at its last sample (``control``: NaN):
  ``settling_time = inf``;
- the final value is 0 (relative band and rise limits undefined; ``control`` silently uses the
  last sample instead when ``final_output=0``): ``rise_time = settling_time = inf``,
  ``overshoot = undershoot = 0``; ``peak`` and ``peak_time`` are those of the samples;
- the final value is not finite, a valid sample is not finite, or a case has no valid sample
  (``count = 0``): every figure is ``inf`` (``control`` gives NaN, and ``inf`` for the peak).

Cases of one batch may have different horizons: give ``t`` per case, ``(B, N)``, padded, with
``count (B,)`` valid samples each; samples at index ``>= count[b]`` are ignored.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["StepInfo", "step_info"]


class StepInfo(NamedTuple):
    """The figures of :func:`step_info`, each an array ``(B,)``: times in the units of ``t``,
    ``overshoot`` and ``undershoot`` in percent of the final value, ``peak`` in the units of
    ``y``. Fields can also be read by name, ``info["overshoot"]``, as from a dict."""

    settling_time: np.ndarray
    overshoot: np.ndarray
    rise_time: np.ndarray
    peak: np.ndarray
    peak_time: np.ndarray
    undershoot: np.ndarray

    def __getitem__(self, key):  # type: ignore[override]
        """``info["settling_time"]`` as well as ``info.settling_time`` and ``info[0]``."""
        if isinstance(key, str):
            return getattr(self, key)
        return tuple.__getitem__(self, key)


def _first(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first True per row and whether there is one."""
    return np.argmax(mask, axis=-1), np.any(mask, axis=-1)


def step_info(
    t,
    y,
    final,
    settling_threshold: float = 0.02,
    rise_limits: tuple[float, float] = (0.1, 0.9),
    count=None,
) -> StepInfo:
    """Step-response figures of ``B`` responses (see the module docstring for the definitions).

    Args:
      t: sample times, ``(N,)`` shared or ``(B, N)`` per case, increasing.
      y: responses ``(B, N)`` (or ``(N,)`` for one case).
      final: final (steady-state) values ``(B,)`` (or a scalar).
      settling_threshold: half-width of the settling band, relative to ``final`` (0.02: 2 %).
      rise_limits: ``(lo, hi)`` fractions of ``final`` between which the rise time is taken.
      count: valid samples per case ``(B,)`` (default: all ``N``); later samples are ignored.

    Returns:
      A :class:`StepInfo` of arrays ``(B,)`` (float64, ``inf`` where a figure does not exist).

    >>> t = np.linspace(0.0, 10.0, 1001)
    >>> info = step_info(t, 1.0 - np.exp(-t)[None], np.array([1.0]))
    >>> float(info.settling_time[0]), float(info.overshoot[0]), float(info.rise_time[0])
    (3.92, 0.0, 2.2)
    """
    y = np.atleast_2d(np.asarray(y, dtype=np.float64))
    batch, length = y.shape
    final = np.broadcast_to(np.asarray(final, dtype=np.float64), (batch,))
    t = np.broadcast_to(np.asarray(t, dtype=np.float64), (batch, length))
    if count is None:
        count = np.full(batch, length)
    count = np.clip(np.broadcast_to(np.asarray(count), (batch,)), 0, length)
    valid = np.arange(length)[None, :] < count[:, None]
    rows = np.arange(batch)

    usable = np.isfinite(final) & (count > 0) & np.all(np.isfinite(y) | ~valid, axis=-1)
    nonzero = usable & (final != 0.0)
    yf = np.where(nonzero, final, 1.0)[:, None]  # a safe divisor; the masks pick the cases
    sgn = np.sign(yf)
    y_safe = np.where(valid, y, 0.0)

    def time_at(index: np.ndarray) -> np.ndarray:
        return t[rows, index]

    # rise time: first samples at or beyond the two limits, in the direction of the final value
    lo_index, lo_found = _first(valid & (sgn * (y_safe - rise_limits[0] * yf) >= 0))
    hi_index, hi_found = _first(valid & (sgn * (y_safe - rise_limits[1] * yf) >= 0))
    rise = np.where(lo_found & hi_found, time_at(hi_index) - time_at(lo_index), np.inf)

    # settling time: the sample after the last one outside the band
    with np.errstate(invalid="ignore", divide="ignore"):
        outside = valid & (np.abs(y_safe / yf - 1) >= settling_threshold)
    last_outside = length - 1 - np.argmax(outside[:, ::-1], axis=-1)
    settled = np.where(np.any(outside, axis=-1), last_outside + 1, 0)
    settling = np.where(settled < count, time_at(np.minimum(settled, length - 1)), np.inf)

    # overshoot and undershoot, relative to the final value
    signed = sgn * y_safe
    y_os = np.max(np.where(valid, signed, -np.inf), axis=-1)
    dy_os = np.abs(y_os) - np.abs(yf[:, 0])
    overshoot = np.where(dy_os > 0, np.abs(100.0 * dy_os / yf[:, 0]), 0.0)
    us_index = np.argmin(np.where(valid, signed, np.inf), axis=-1)
    y_us = y_safe[rows, us_index]
    undershoot = np.where(sgn[:, 0] * y_us < 0, -100.0 * y_us / yf[:, 0], 0.0)

    # peak: the first sample of the largest |y|
    peak_index = np.argmax(np.where(valid, np.abs(y_safe), -np.inf), axis=-1)
    peak = np.abs(y_safe[rows, peak_index])
    peak_time = time_at(peak_index)

    inf = np.full(batch, np.inf)
    zero_final = usable & ~nonzero
    return StepInfo(
        settling_time=np.where(nonzero, settling, inf),
        overshoot=np.where(nonzero, overshoot, np.where(zero_final, 0.0, inf)),
        rise_time=np.where(nonzero, rise, inf),
        peak=np.where(usable, peak, inf),
        peak_time=np.where(usable, peak_time, inf),
        undershoot=np.where(nonzero, undershoot, np.where(zero_final, 0.0, inf)),
    )
