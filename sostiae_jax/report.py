"""Arrays -> results: every reported figure of a chunk, and the status of each case.

For the gains the search chose, the responses on the reporting grid (setpoint and load step,
``y`` and ``u``; :func:`sostiae_jax.objective.simulate_runs`), then per lane, batched where it
pays: the objective and its parts, MATLAB ``stepinfo`` figures (:mod:`sostiae_jax.stepinfo`),
margins, Ms and Mt (:mod:`sostiae_jax.frequency`), the poles and stability
(:mod:`sostiae_jax.stability`, with the exact-delay Nyquist test), the control effort, and the
status. A robust problem's members are reported one by one and aggregated.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from .batching import Chunk, Group, Member, _put
from .case import TuneOptions
from .controller import ControllerLaw, frequency_response, high_frequency_gain
from .interrupt import check
from .objective import simulate_runs
from .result import BatchResult, RobustResult, Status, TuneResult
from .search import SearchOutcome
from .stability import lanes_poles, loop_batch, stability_margin

__all__ = ["report_chunk", "report_warm_ups", "criterion_value", "LIMIT_TOLERANCE"]

#: A result whose Ms, Mt, peak |u| or high-frequency gain exceeds its limit by more than this
#: fraction gets the matching ``*_limit_exceeded`` status.
LIMIT_TOLERANCE = 0.01


def criterion_value(criterion: str, t: np.ndarray, error: np.ndarray):
    """The trapezoidal IAE, ISE or ITAE of ``error`` on ``t``: a float for one response
    ``(n,)``, an array ``(B,)`` for ``B`` responses ``(B, n)``."""
    if criterion == "ise":
        integrand = error * error
    elif criterion == "itae":
        integrand = t * np.abs(error)
    else:
        integrand = np.abs(error)
    value = np.trapezoid(integrand, t, axis=-1)
    return float(value) if np.ndim(value) == 0 else value


#: The per-lane integrals and peaks that :class:`_Figures` computes for each grid's lanes.
_INTEGRALS = ("criterion", "iae", "load_iae", "load_peak", "peak", "variation")


def _final_values(cases: list, laws: ControllerLaw) -> np.ndarray:
    """Each lane's closed-loop DC gain from the setpoint, ``G F / (1 + G C)`` at ``s -> 0``
    (1 where that is not finite), for the lanes' batched ``laws``."""
    omega = np.array([1e-9 / case.ts for case in cases])
    points = np.empty(len(cases), dtype=complex)
    plant = np.empty(len(cases), dtype=complex)
    for lane, case in enumerate(cases):
        if case.sample_time:
            points[lane] = np.exp(1j * omega[lane] * case.sample_time)
            plant[lane] = case.plant.sampled_frequency_response(
                case.sample_time, omega[lane : lane + 1]
            )[0]
        else:
            points[lane] = 1j * omega[lane]
            plant[lane] = case.plant.frequency_response(omega[lane : lane + 1])[0]
    c, f = frequency_response(laws, points[:, None])
    with np.errstate(all="ignore"):
        value = (plant * f[:, 0] / (1.0 + plant * c[:, 0])).real
    return np.where(np.isfinite(value), value, 1.0)


class _Figures:
    """The batched figures of a group's lanes at their final gains (frequency domain, the
    exact-delay stability decision, step figures)."""

    def __init__(
        self,
        members: list[Member],
        gains: np.ndarray,
        stable: np.ndarray,
        runs,
        target: np.ndarray,
    ):
        from .frequency import loop_of_cases
        from .margins import margins
        from .nyquist import nyquist_of_cases
        from .stepinfo import StepInfo, step_info

        cases = [m.case for m in members]
        loop = loop_of_cases(cases, gains)
        self.margins = margins(loop, np.array([case.ts for case in cases], dtype=np.float64))
        self.stable = stable.copy()
        delayed = [i for i, c in enumerate(cases) if c.plant.delay > 0.0 and not c.sample_time]
        if delayed:
            nyquist = nyquist_of_cases([cases[i] for i in delayed], gains[delayed])
            for k, i in enumerate(delayed):  # decide on the exact delay where it is conclusive
                if nyquist.conclusive[k]:
                    self.stable[i] = bool(nyquist.stable[k])
        #: the lanes' laws at their gains (batched; Kd = 0 for PI), for the final values and
        #: the noise gains
        self.laws = loop.law
        finals = _final_values(cases, self.laws)
        # the step figures of the lanes of each grid together, on that grid's own samples (a
        # batch's responses are padded to its longest grid)
        lanes_of: dict = {}
        for lane, member in enumerate(members):
            lanes_of.setdefault(member.report, []).append(lane)
        step = {name: np.empty(len(members)) for name in StepInfo._fields}
        #: per lane: the criterion's integral, the IAE, the load response's IAE and peak, the
        #: control's peak and total variation, each on the lane's own samples
        self.integrals = {name: np.empty(len(members)) for name in _INTEGRALS}
        for grid, lanes in lanes_of.items():
            count, t = grid.n_steps + 1, grid.times
            y, u, y_load = (np.ascontiguousarray(r[:count, lanes].T) for r in runs)
            info = step_info(t, y, finals[lanes])
            for name in StepInfo._fields:
                step[name][lanes] = info[name]
            error = target[lanes, :count] - y
            # an unstable lane's run away response may overflow here: its figures are inf
            with np.errstate(over="ignore", invalid="ignore"):
                for criterion in ("iae", "ise", "itae"):
                    same = [k for k, lane in enumerate(lanes) if cases[lane].criterion == criterion]
                    if same:
                        values = criterion_value(criterion, t, error[same])
                        self.integrals["criterion"][np.asarray(lanes)[same]] = values
                self.integrals["iae"][lanes] = np.trapezoid(np.abs(1.0 - y), t, axis=-1)
                self.integrals["load_iae"][lanes] = np.trapezoid(np.abs(y_load), t, axis=-1)
                self.integrals["load_peak"][lanes] = np.max(np.abs(y_load), axis=-1)
                self.integrals["peak"][lanes] = np.max(np.abs(u), axis=-1)
                self.integrals["variation"][lanes] = np.sum(np.abs(np.diff(u, axis=-1)), axis=-1)
        self.step = StepInfo(**step)
        #: each lane's target on its reporting grid (the batch's, built with it)
        self.target = target

    def margin(self, lane: int):
        from .margins import Margins

        return Margins(*(float(np.asarray(v)[lane]) for v in self.margins))


def _member_result(
    member: Member,
    gains: np.ndarray,
    theta: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    runs: tuple[np.ndarray, np.ndarray, np.ndarray],
    figures: _Figures,
    lane: int,
    poles: np.ndarray,
    starts: int,
    iterations: int,
) -> TuneResult:
    case, grid = member.case, member.report
    count = grid.n_steps + 1
    t = grid.times
    y, u, y_load = (np.asarray(r[:count]) for r in runs)
    y_target = figures.target[lane, :count].copy()
    kp, ki = float(gains[0]), float(gains[1])
    kd = float(gains[2]) if case.structure != "PI" else 0.0
    gains = np.array([kp, ki, kd])
    stable = bool(figures.stable[lane])
    robust = figures.margin(lane)
    law = ControllerLaw(*(np.asarray(field)[lane] for field in figures.laws))
    noise_gain = float(high_frequency_gain(law, bool(case.sample_time)))
    integral = {name: float(values[lane]) for name, values in figures.integrals.items()}
    load_iae = integral["load_iae"]
    objective = integral["criterion"] + case.load_weight * load_iae
    if stable:
        peak = integral["peak"]
        variation = integral["variation"]
        info = {
            key: float(np.asarray(figures.step[key])[lane])
            for key in ("settling_time", "overshoot", "rise_time")
        }
        at_cap = np.any((theta >= upper * (1 - 1e-9)) & (upper > lower))
        status = Status.GAIN_AT_UPPER_BOUND if at_cap else Status.SUCCESSFUL
        for limit, value, code in (
            (case.noise_max, noise_gain, Status.NOISE_LIMIT_EXCEEDED),
            (case.u_max, peak, Status.U_LIMIT_EXCEEDED),
            (case.mt_max, robust.mt, Status.MT_LIMIT_EXCEEDED),
            (case.ms_max, robust.ms, Status.MS_LIMIT_EXCEEDED),
        ):
            if limit is not None and value > limit * (1.0 + LIMIT_TOLERANCE):
                status = code
        if not np.any(gains != 0.0):
            status = Status.ZERO_GAINS
    else:
        peak = variation = math.inf
        info = {"settling_time": math.inf, "overshoot": math.inf, "rise_time": math.inf}
        status = Status.NO_STABLE_SOLUTION
    return TuneResult(
        plant=case.plant,
        structure=case.structure,
        ts=case.ts,
        po=case.po,
        kp=kp,
        ki=ki,
        kd=kd,
        tf=case.tf,
        objective=objective,
        iae=integral["iae"],
        settling_time=info["settling_time"],
        overshoot=info["overshoot"],
        rise_time=info["rise_time"],
        poles=poles,
        stable=bool(stable),
        status=status,
        dt=grid.dt,
        starts=starts,
        iterations=iterations,
        t=t,
        y=y,
        y_target=y_target,
        margins=robust,
        ms_max=case.ms_max,
        peak_control=peak,
        control_variation=variation,
        criterion=case.criterion,
        load_iae=load_iae,
        load_peak=integral["load_peak"],
        setpoint_weight=case.setpoint_weight,
        derivative_weight=case.derivative_weight,
        sample_time=case.sample_time,
        mt_max=case.mt_max,
        u_max=case.u_max,
        noise_max=case.noise_max,
        noise_gain=noise_gain,
        load_weight=case.load_weight,
        u=u,
        y_load=y_load,
    )


def _is_pi(group: Group) -> np.ndarray:
    return np.array([m.case.structure == "PI" for m in group.members])


def _runs_arguments(group: Group, gains: np.ndarray) -> tuple:
    """The arguments of :func:`~sostiae_jax.objective.simulate_runs` for ``group``'s lanes
    at absolute ``gains`` ``(lanes, 3)``."""
    batch = group.report
    spec = batch.spec._replace(use_load=False, use_u=False, use_freq=False, use_noise=False)
    return batch.arrays, _put(gains), spec


def _group_runs(group: Group, gains: np.ndarray):
    check()
    y, u, y_load = simulate_runs(*_runs_arguments(group, gains))
    return np.asarray(y), np.asarray(u), np.asarray(y_load)


def report_warm_ups(chunk: Chunk) -> list[Callable[[], None]]:
    """The warm-ups of :func:`report_chunk`'s programs (the responses every result reports; a
    step per group; see :meth:`sostiae_jax._setup._Program.warm`)."""
    return [partial(_warm_runs, group) for group in chunk.groups]


def _warm_runs(group: Group) -> None:
    simulate_runs.warm(*_runs_arguments(group, np.zeros((len(group.slots), 3))))


def _robust_status(results: list[TuneResult]) -> Status:
    if not all(r.stable for r in results):
        return Status.NO_STABLE_SOLUTION
    order = (
        Status.MS_LIMIT_EXCEEDED,
        Status.MT_LIMIT_EXCEEDED,
        Status.U_LIMIT_EXCEEDED,
        Status.NOISE_LIMIT_EXCEEDED,
        Status.GAIN_AT_UPPER_BOUND,
        Status.ZERO_GAINS,
    )
    found = {r.status for r in results}
    for status in order:
        if status in found:
            return status
    return Status.SUCCESSFUL


def report_chunk(
    chunk: Chunk, outcome: SearchOutcome, options: TuneOptions, starts: int | None = None
) -> list[Any]:
    """A :class:`TuneResult` (or :class:`RobustResult`) per real problem of ``chunk``."""
    starts = options.starts if starts is None else starts
    custom = getattr(outcome, "member_objective", None)
    member_results: dict[tuple[int, int], TuneResult] = {}
    for group in chunk.groups:
        if group.loops is None:
            group.loops = loop_batch(group.members)
        problems = np.array([p for p, _ in group.slots])
        gains = outcome.theta[problems] * chunk.scale[problems]
        runs = _group_runs(group, gains)
        stable = stability_margin(group.loops, gains[:, None, :])[:, 0] < 0.0
        pd_gains = np.where(_is_pi(group)[:, None] * np.array([False, False, True]), 0.0, gains)
        target = np.asarray(group.report.arrays.target)
        figures = _Figures(group.members, pd_gains, stable, runs, target)
        poles = lanes_poles(group.loops, gains)
        for lane, (problem, member) in enumerate(group.slots):
            if problem >= len(chunk.items) or (problem, member) in member_results:
                continue
            result = _member_result(
                group.members[lane],
                gains[lane],
                outcome.theta[problem],
                chunk.lower[problem],
                chunk.upper[problem],
                (runs[0][:, lane], runs[1][:, lane], runs[2][:, lane]),
                figures,
                lane,
                poles[lane],
                starts,
                outcome.evaluations,
            )
            if custom is not None:  # a custom objective: its value, not the built-in one's
                result = dataclasses.replace(result, objective=float(custom[problem, member]))
            member_results[(problem, member)] = result
    results: list[Any] = []
    for index, item in enumerate(chunk.items):
        members = [member_results[(index, m)] for m in range(len(item.members))]
        if len(members) == 1 and item.problem.aggregate == "mean":
            results.append(members[0])
            continue
        values = np.array([r.objective for r in members])
        if item.problem.aggregate == "max":
            objective = float(np.max(values))
        else:
            objective = float(np.dot(np.asarray(item.problem.weights), values))
        lead = members[0]
        results.append(
            RobustResult(
                structure=lead.structure,
                kp=lead.kp,
                ki=lead.ki,
                kd=lead.kd,
                tf=lead.tf,
                aggregate=item.problem.aggregate,
                objective=objective,
                stable=all(r.stable for r in members),
                status=_robust_status(members),
                members=BatchResult(members),
            )
        )
    return results
