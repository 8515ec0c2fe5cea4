"""Results: per-case figures, a status code per case, records, JSON, CSV and DataFrames.

Following diffrax's ``RESULTS``, a batched call never raises for one bad case: each
:class:`TuneResult` carries a :class:`Status`. ``stable`` says whether the closed loop is stable:
all poles ``Re < 0``; for a sampled controller all eigenvalues of the discrete loop inside the
unit circle; with a dead time, decided on the exact delay by a Nyquist test where that is
conclusive (else by the poles of the dead time's Pade(8) stand-in, see
:mod:`sostiae_jax.stability`). A :class:`RobustResult` holds one controller for a plant family
and every member's figures.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .controller import controller_tf, reference_tf
from .plant import Plant

__all__ = ["Status", "TuneResult", "BatchResult", "RobustResult", "RESULT_KEYS"]


class Status(enum.IntEnum):
    """Outcome of one case.

    - ``SUCCESSFUL``: a stable controller, every gain strictly inside its bounds or on its lower
      bound, every limit met.
    - ``GAIN_AT_UPPER_BOUND``: stable, but a gain sits on its upper cap; the optimum may lie
      beyond it (raise ``upper``).
    - ``NO_STABLE_SOLUTION``: no start reached a stable closed loop (for a family: no single
      controller stabilised every member; see ``unstable_members``); the gains returned are the
      best unstable point and must not be used.
    - ``ZERO_GAINS``: the best stable point has every gain zero, so the "controller" does nothing
      (for example a plant of negative gain, which non-negative gains cannot control: negate the
      plant, or widen the bounds).
    - ``MS_LIMIT_EXCEEDED``, ``MT_LIMIT_EXCEEDED``, ``U_LIMIT_EXCEEDED``,
      ``NOISE_LIMIT_EXCEEDED``: stable, but the maximum sensitivity, the maximum complementary
      sensitivity, the peak control signal or the high-frequency gain exceeds its limit by more
      than 1 %: the spec and the limit conflict (ask for a slower Ts or more overshoot, or relax
      the limit).
    """

    SUCCESSFUL = 0
    GAIN_AT_UPPER_BOUND = 1
    NO_STABLE_SOLUTION = 2
    ZERO_GAINS = 3
    MS_LIMIT_EXCEEDED = 4
    MT_LIMIT_EXCEEDED = 5
    U_LIMIT_EXCEEDED = 6
    NOISE_LIMIT_EXCEEDED = 7

    @property
    def label(self) -> str:
        return self.name.lower()


#: The scalar keys of every record, JSON object and CSV row, in order: the case (``name`` to
#: ``delay``), the gains, the figures, and the case's options (``criterion`` to ``noise_max``;
#: an option the case does not use, such as ``tf`` of a PI or ``sample_time`` of a continuous
#: controller, is ``None``).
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
    "mt",
    "peak_control",
    "control_variation",
    "criterion",
    "load_weight",
    "load_iae",
    "load_peak",
    "setpoint_weight",
    "derivative_weight",
    "sample_time",
    "ms_max",
    "mt_max",
    "u_max",
    "noise_max",
    "noise_gain",
)


def _json_value(value: Any) -> Any:
    if isinstance(value, Status):
        return value.label
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    return value


@dataclass(frozen=True)
class TuneResult:
    """The tuned controller for one case and every figure the package reports for it.

    Gains are in absolute units: ``kp`` (-), ``ki`` (1/s), ``kd`` (s), ``tf`` (s, PIDF only).
    ``objective`` is the minimised value: the ``criterion`` (``"iae"``: eq. 4; ``"ise"``,
    ``"itae"``) of ``target - y`` plus ``load_weight * load_iae``; ``iae`` is the IAE to the unit
    step (the paper's comparison figure); ``load_iae`` and ``load_peak`` describe ``y`` after a
    unit load step at the plant input (setpoint 0); all trapezoidal on the reporting grid ``t``.
    ``settling_time`` (s, 2 % band), ``overshoot`` (%) and ``rise_time`` (s, 10-90 %) follow
    MATLAB ``stepinfo`` as ``control.step_info`` computes them; for an unstable result they are
    ``inf``. ``poles`` are the closed-loop poles (``z``-plane for a sampled controller; with a
    dead time, of its Pade stand-in). ``gain_margin``, ``phase_margin`` (deg), ``delay_margin``
    (s), ``ms`` and ``mt`` come from the exact frequency response (see
    :mod:`sostiae_jax.frequency`); ``peak_control`` and ``control_variation`` describe ``u(t)``
    for the unit step (for ideal PID without the derivative's impulse at t = 0);
    ``noise_gain`` is the controller's high-frequency gain.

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
    poles: np.ndarray = field(repr=False)
    stable: bool
    status: Status
    dt: float
    starts: int
    iterations: int
    t: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    y_target: np.ndarray = field(repr=False)
    margins: Any = field(default=None, repr=False)
    ms_max: float | None = None
    peak_control: float = math.nan
    control_variation: float = math.nan
    criterion: str = "iae"
    load_iae: float = math.nan
    load_peak: float = math.nan
    setpoint_weight: float = 1.0
    derivative_weight: float = 1.0
    sample_time: float | None = None
    mt_max: float | None = None
    u_max: float | None = None
    noise_max: float | None = None
    noise_gain: float = math.nan
    load_weight: float = 0.0
    u: np.ndarray | None = field(default=None, repr=False)
    y_load: np.ndarray | None = field(default=None, repr=False)

    def __repr__(self) -> str:
        spec = f"Ts={self.ts:g} s, PO={self.po:g} %"
        sampled = f", h={self.sample_time:g} s" if self.sample_time else ""
        filtered = f" Tf={self.tf:.4g}" if self.structure == "PIDF" else ""
        return (
            f"TuneResult({self.structure} on {self.name}, {spec}{sampled}: Kp={self.kp:.4g} "
            f"Ki={self.ki:.4g} Kd={self.kd:.4g}{filtered}; {self.criterion} objective "
            f"{self.objective:.5g}, IAE {self.iae:.4g}, Ts {self.settling_time:.4g} s, "
            f"PO {self.overshoot:.3g} %; {self.status.label})"
        )

    def _margin(self, name: str) -> float:
        return float(getattr(self.margins, name)) if self.margins is not None else math.nan

    @property
    def gain_margin(self) -> float:
        """Gain margin (linear), on the exact dead time; ``inf`` if the phase never hits -180."""
        return self._margin("gain_margin")

    @property
    def phase_margin(self) -> float:
        """Phase margin in degrees, on the exact dead time."""
        return self._margin("phase_margin")

    @property
    def delay_margin(self) -> float:
        """Extra dead time (s) the loop tolerates: phase margin / gain-crossover frequency."""
        return self._margin("delay_margin")

    @property
    def ms(self) -> float:
        """Maximum sensitivity ``max |1/(1 + L(jw))|`` on the exact dead time."""
        return self._margin("ms")

    @property
    def mt(self) -> float:
        """Maximum complementary sensitivity ``max |L/(1 + L)|`` on the exact dead time."""
        return self._margin("mt")

    @property
    def name(self) -> str:
        return self.plant.label()

    @property
    def delay(self) -> float:
        """The plant's input dead time in seconds."""
        return self.plant.delay

    @property
    def max_pole_real(self) -> float:
        """Largest pole real part (< 0 when stable); for a sampled loop the largest ``|z| - 1``."""
        if not self.poles.size:
            return -math.inf
        if self.sample_time:
            return float(np.max(np.abs(self.poles)) - 1.0)
        return float(np.max(self.poles.real))

    def controller(self):
        """The feedback part ``C`` of the tuned controller (``u = F r - C y``) as a
        ``control.TransferFunction``; discrete with ``dt = sample_time`` if sampled."""
        return controller_tf(self.kp, self.ki, self.kd, self.structure, self.tf, self.sample_time)

    def reference_controller(self):
        """The part ``F = Kp b + Ki/s + c D(s)`` on the setpoint (equal to :meth:`controller`
        unless the controller is 2-DOF)."""
        return reference_tf(
            self.kp,
            self.ki,
            self.kd,
            self.structure,
            self.tf,
            self.sample_time,
            self.setpoint_weight,
            self.derivative_weight,
        )

    def loop(self):
        """The closed loop from the setpoint, ``G F / (1 + G C)``, as a
        ``control.TransferFunction`` built by exact polynomial arithmetic (poles: those of the
        loop, nothing cancelled numerically). Continuous controllers leave the dead time out; a
        sampled one gives the discrete loop with the plant's zero-order hold and the dead time
        as ``z^-m``."""
        import control

        plant = self.plant.tf()
        if self.sample_time:
            plant = control.c2d(plant, self.sample_time, "zoh")
        feedback, reference = self.controller(), self.reference_controller()
        n_p, d_p = (np.asarray(x[0][0], dtype=float) for x in (plant.num, plant.den))
        n_c, d_c = (np.asarray(x[0][0], dtype=float) for x in (feedback.num, feedback.den))
        n_f, d_f = (np.asarray(x[0][0], dtype=float) for x in (reference.num, reference.den))
        if self.sample_time:
            d_p = np.polymul(d_p, np.eye(1, int(round(self.delay / self.sample_time)) + 1)[0])
        extra, _ = np.polydiv(d_c, d_f)  # F's states are a subset of C's
        num = np.polymul(np.polymul(n_f, n_p), extra)
        den = np.polyadd(np.polymul(d_c, d_p), np.polymul(n_c, n_p))
        if self.sample_time:
            return control.tf(num, den, self.sample_time)
        return control.tf(num, den)

    def to_dict(self) -> dict[str, Any]:
        """The scalar figures as a JSON-ready dict with the keys of :data:`RESULT_KEYS`, in
        order (non-finite numbers and unused options, such as ``tf`` of a PI or PID, become
        ``None``; ``status`` is its label)."""
        record = {key: _json_value(getattr(self, key)) for key in RESULT_KEYS}
        if self.structure != "PIDF":
            record["tf"] = None
        return record

    def to_json(self) -> str:
        """One JSON object with the keys of :data:`RESULT_KEYS`."""
        return json.dumps(self.to_dict())


class BatchResult(Sequence[TuneResult]):
    """The results of a batched call, in the order of the cases, plus NumPy views.

    ``batch.kp`` (and every other key of :data:`RESULT_KEYS`) is an array over cases of the
    results' attributes: floats (``inf`` kept, an unused option NaN), ``stable`` booleans,
    ``status`` the integer codes of :class:`Status`, ``name``/``structure``/``criterion``
    objects. ``batch.records()`` gives dicts; ``batch.to_csv(path)``, ``batch.to_json()`` and
    ``batch.to_dataframe()`` export them.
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
        if key.startswith("_"):
            raise AttributeError(key)
        if key == "status":
            return np.array([int(r.status) for r in self._results])
        if key in RESULT_KEYS:
            values = [getattr(r, key) for r in self._results]
            if key in ("name", "structure", "criterion"):
                return np.array(values, dtype=object)
            return np.array([math.nan if v is None else v for v in values])
        raise AttributeError(
            f"BatchResult has no attribute {key!r}; its array views are the keys of RESULT_KEYS"
        )

    def __repr__(self) -> str:
        if not self._results:
            return "BatchResult(0 cases)"
        counts: dict[str, int] = {}
        for r in self._results:
            counts[r.status.label] = counts.get(r.status.label, 0) + 1
        statuses = ", ".join(f"{n} {label}" for label, n in counts.items())
        objective = np.array([r.objective for r in self._results], dtype=float)
        objective = objective[np.isfinite(objective)]
        spread = (
            f"objective min {np.min(objective):.4g}, median {np.median(objective):.4g}, "
            f"max {np.max(objective):.4g}"
            if objective.size
            else "no finite objective"
        )
        lines = [f"BatchResult({len(self)} cases: {statuses}; {spread})"]
        shown = self._results[:5]
        lines += [f"  [{i}] {r!r}" for i, r in enumerate(shown)]
        if len(self) > len(shown):
            lines.append(f"  ... ({len(self) - len(shown)} more)")
        return "\n".join(lines)

    def records(self) -> list[dict[str, Any]]:
        """One dict per case (see :meth:`TuneResult.to_dict`)."""
        return [r.to_dict() for r in self._results]

    def to_json(self) -> str:
        """A JSON array of the records."""
        return json.dumps(self.records())

    def to_csv(self, path: str | None = None) -> str:
        """Write the records as CSV (header :data:`RESULT_KEYS`); returns the text."""
        from .table import csv_text, write_atomic

        text = csv_text(RESULT_KEYS, self.records())
        if path is not None:
            write_atomic(path, text)
        return text

    def to_dataframe(self):
        """The records as a ``pandas.DataFrame`` (one row per case, columns
        :data:`RESULT_KEYS`; needs the optional ``pandas`` extra)."""
        from .table import dataframe

        return dataframe(self.records(), RESULT_KEYS)


#: The keys of a robust result's record besides ``members``.
ROBUST_KEYS = (
    "structure",
    "kp",
    "ki",
    "kd",
    "tf",
    "aggregate",
    "objective",
    "stable",
    "status",
    "settling_time",
    "overshoot",
    "ms",
    "unstable_members",
)


@dataclass(frozen=True)
class RobustResult:
    """One controller for a plant family (:func:`sostiae_jax.tune_robust`).

    ``objective`` is the aggregate (``"max"`` or weighted ``"mean"``) of the members'
    objectives at the shared gains; ``stable`` is True when every member's loop is stable;
    ``members`` is a :class:`BatchResult` of every member's figures, in input order;
    ``settling_time``, ``overshoot`` and ``ms`` are the worst (largest) over the members;
    ``unstable_members`` lists the indices of members whose loop is unstable.
    """

    structure: str
    kp: float
    ki: float
    kd: float
    tf: float
    aggregate: str
    objective: float
    stable: bool
    status: Status
    members: BatchResult = field(repr=False)

    @property
    def settling_time(self) -> float:
        return float(np.max(self.members.settling_time))

    @property
    def overshoot(self) -> float:
        return float(np.max(self.members.overshoot))

    @property
    def ms(self) -> float:
        return float(np.max(self.members.ms))

    @property
    def unstable_members(self) -> list[int]:
        return [i for i, r in enumerate(self.members) if not r.stable]

    def controller(self):
        """The shared controller's feedback part as a ``control.TransferFunction``."""
        return self.members[0].controller()

    def __repr__(self) -> str:
        return (
            f"RobustResult({self.structure} for {len(self.members)} members, {self.aggregate}: "
            f"Kp={self.kp:.4g} Ki={self.ki:.4g} Kd={self.kd:.4g}; objective "
            f"{self.objective:.5g}, worst Ts {self.settling_time:.4g} s, worst PO "
            f"{self.overshoot:.3g} %, worst Ms {self.ms:.3g}; {self.status.label})"
        )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict: :data:`ROBUST_KEYS` and ``members`` (a list of member records)."""
        record = {key: _json_value(getattr(self, key)) for key in ROBUST_KEYS}
        if self.structure != "PIDF":
            record["tf"] = None
        record["members"] = self.members.records()
        return record

    def to_json(self) -> str:
        return json.dumps(self.to_dict())
