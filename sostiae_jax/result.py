"""Results: per-case figures, a status code per case, and export to records, JSON and CSV.

Following diffrax's ``RESULTS``, a batched call never raises for one bad case: each
:class:`TuneResult` carries a :class:`Status`, and ``stable`` says whether the closed loop passed
the eigenvalue check (all poles ``Re < 0``; with a dead time, the poles of its Pade stand-in).
"""

from __future__ import annotations

import csv
import enum
import io
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np

from .plant import Plant
from .robustness import ControlEffort, Margins
from .structures import controller_tf

__all__ = ["Status", "TuneResult", "BatchResult", "RESULT_KEYS"]


class Status(enum.IntEnum):
    """Outcome of one case.

    - ``SUCCESSFUL``: a stable controller, every gain strictly inside its bounds or on its lower
      bound.
    - ``GAIN_AT_UPPER_BOUND``: stable, but a gain sits on its upper cap; the optimum may lie
      beyond it (raise ``upper``).
    - ``NO_STABLE_SOLUTION``: no start reached a stable closed loop; the gains returned are the
      best unstable point and must not be used.
    - ``ZERO_GAINS``: the best stable point has every gain zero, so the "controller" does nothing
      (for example a plant of negative gain, which non-negative gains cannot control: negate the
      plant, or widen the bounds).
    - ``MS_LIMIT_EXCEEDED``: stable, but the maximum sensitivity exceeds ``ms_max`` by more than
      1 %: the spec and the limit conflict (ask for a slower Ts or more overshoot).
    """

    SUCCESSFUL = 0
    GAIN_AT_UPPER_BOUND = 1
    NO_STABLE_SOLUTION = 2
    ZERO_GAINS = 3
    MS_LIMIT_EXCEEDED = 4

    @property
    def label(self) -> str:
        return self.name.lower()


#: The scalar keys of every record, JSON object and CSV row, in order.
RESULT_KEYS = (
    "name",
    "structure",
    "ts",
    "po",
    "delay",
    "kp",
    "ki",
    "kd",
    "tf",
    "objective",
    "iae",
    "settling_time",
    "overshoot",
    "rise_time",
    "stable",
    "status",
    "dt",
    "starts",
    "iterations",
    "max_pole_real",
    "gain_margin",
    "phase_margin",
    "delay_margin",
    "ms",
    "peak_control",
    "control_variation",
)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


@dataclass(frozen=True)
class TuneResult:
    """The tuned controller for one case and every figure the package reports for it.

    Gains are in absolute units: ``kp`` (-), ``ki`` (1/s), ``kd`` (s), ``tf`` (s, PIDF only).
    ``objective`` is the eq. (4) IAE between target and response; ``iae`` is the IAE to the unit
    step (the paper's comparison figure); both trapezoidal on the reporting grid ``t``.
    ``settling_time`` (s, 2 % band), ``overshoot`` (%) and ``rise_time`` (s, 10-90 %) follow
    MATLAB ``stepinfo`` as computed by ``control.step_info``; for an unstable result they are
    ``inf``. ``poles`` are the closed-loop poles (with a dead time: of its Pade stand-in; the
    ``stable`` flag of a dead-time loop is decided on the exact delay by a Nyquist test).
    ``gain_margin``, ``phase_margin`` (deg), ``delay_margin`` (s) and ``ms`` come from the exact
    frequency response (see :mod:`sostiae_jax.robustness`); ``peak_control`` and
    ``control_variation`` describe ``u(t)`` for the unit step (for ideal PID without the
    derivative's impulse at t = 0).

    >>> from sostiae_jax import tune
    >>> r = tune("1/(s+1)^3", ts=2.5, po=1.0)
    >>> round(r.kp, 3), r.status.label, r.controller().den[0][0].tolist()
    (2.865, 'successful', [1.0, 0.0])
    >>> record = r.to_dict()
    >>> record["status"], record["stable"], round(record["ms"], 2)
    ('successful', True, 1.32)
    """

    plant: Plant
    structure: str
    ts: float
    po: float
    kp: float
    ki: float
    kd: float
    tf: float
    objective: float
    iae: float
    settling_time: float
    overshoot: float
    rise_time: float
    poles: np.ndarray
    stable: bool
    status: Status
    dt: float
    starts: int
    iterations: int
    t: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    y_target: np.ndarray = field(repr=False)
    margins: Margins | None = field(default=None, repr=False)
    ms_max: float | None = None
    effort: ControlEffort | None = field(default=None, repr=False)

    @property
    def peak_control(self) -> float:
        """Peak ``|u(t)|`` for the unit step (ideal PID: the impulse at t = 0 excluded)."""
        return self.effort.peak if self.effort else math.nan

    @property
    def control_variation(self) -> float:
        """Total variation ``sum |u[k+1] - u[k]|`` of the control signal for the unit step."""
        return self.effort.total_variation if self.effort else math.nan

    @property
    def gain_margin(self) -> float:
        """Gain margin (linear), on the exact dead time; ``inf`` if the phase never hits -180."""
        return self.margins.gain_margin if self.margins else math.nan

    @property
    def phase_margin(self) -> float:
        """Phase margin in degrees, on the exact dead time."""
        return self.margins.phase_margin if self.margins else math.nan

    @property
    def delay_margin(self) -> float:
        """Extra dead time (s) the loop tolerates: phase margin / gain-crossover frequency."""
        return self.margins.delay_margin if self.margins else math.nan

    @property
    def ms(self) -> float:
        """Maximum sensitivity ``max |1/(1 + L(jw))|`` on the exact dead time."""
        return self.margins.ms if self.margins else math.nan

    @property
    def name(self) -> str:
        return self.plant.label()

    @property
    def delay(self) -> float:
        """The plant's input dead time in seconds."""
        return self.plant.delay

    @property
    def max_pole_real(self) -> float:
        """Largest real part among the closed-loop poles (< 0 when stable)."""
        return float(np.max(self.poles.real)) if self.poles.size else -math.inf

    def controller(self) -> control.TransferFunction:
        """The tuned controller ``C(s)`` as a ``control.TransferFunction``."""
        return controller_tf(self.kp, self.ki, self.kd, self.structure, self.tf)

    def loop(self) -> control.TransferFunction:
        """The closed loop ``C G / (1 + C G)`` without the dead time (python-control)."""
        return control.feedback(self.controller() * self.plant.tf(), 1)

    def to_dict(self) -> dict[str, Any]:
        """The scalar figures as a JSON-ready dict (non-finite numbers become ``None``)."""
        record: dict[str, Any] = {}
        for key in RESULT_KEYS:
            value = getattr(self, key)
            if key == "status":
                value = self.status.label
            elif isinstance(value, bool | np.bool_):
                value = bool(value)
            elif isinstance(value, int | np.integer):
                value = int(value)
            elif isinstance(value, float | np.floating):
                value = _finite_or_none(float(value))
            record[key] = value
        return record

    def to_json(self) -> str:
        """One JSON object with the keys of :data:`RESULT_KEYS`."""
        return json.dumps(self.to_dict())


class BatchResult(Sequence[TuneResult]):
    """The results of a batched call, in the order of the cases, plus NumPy views.

    ``batch.kp`` (and every other scalar key) is an array over cases; ``batch.records()`` gives
    dicts; ``batch.to_csv(path)`` and ``batch.to_json()`` export them.
    """

    def __init__(self, results: Sequence[TuneResult]):
        self._results = list(results)

    def __len__(self) -> int:
        return len(self._results)

    def __getitem__(self, index):  # type: ignore[override]
        if isinstance(index, slice):
            return BatchResult(self._results[index])
        return self._results[index]

    def __iter__(self) -> Iterator[TuneResult]:
        return iter(self._results)

    def __getattr__(self, key: str) -> np.ndarray:
        if key in RESULT_KEYS and key not in ("name", "structure", "status"):
            return np.array([getattr(r, key) for r in self._results])
        if key == "status":
            return np.array([int(r.status) for r in self._results])
        raise AttributeError(key)

    def records(self) -> list[dict[str, Any]]:
        """One dict per case (see :meth:`TuneResult.to_dict`)."""
        return [r.to_dict() for r in self._results]

    def to_json(self) -> str:
        """A JSON array of the records."""
        return json.dumps(self.records())

    def to_csv(self, path: str | None = None) -> str:
        """Write the records as CSV (header :data:`RESULT_KEYS`); returns the text."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(RESULT_KEYS), lineterminator="\n")
        writer.writeheader()
        for record in self.records():
            writer.writerow({k: ("" if v is None else v) for k, v in record.items()})
        text = buffer.getvalue()
        if path is not None:
            with open(path, "w", encoding="utf-8", newline="") as handle:
                handle.write(text)
        return text
