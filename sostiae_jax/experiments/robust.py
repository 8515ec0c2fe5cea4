"""Experiment 8: one controller for a plant family (robust tuning) against a nominal design.

(a) A +-40 % gain family on 1/(s+1)^3 (k = 0.6, 1, 1.4) and a lag family 1/((T s + 1)(s + 1)^2)
(T from 0.3 to 3), PID at Ts = 6 s, PO = 5 %: the worst-case (minimax) design against the
nominal plant's design applied to every member (worst IAE to the target, settling time,
overshoot, Ms), with the members' step responses overlaid. (b) FOPDT families e^{-L s}/(s + 1)
with the dead time +-50 % around L/T = 0.2, 0.5, 1 and 2, PI: the robust design against SIMC's
PI of the nominal plant (tau_c = L), applied to every member.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ..api import evaluate_cases, tune_cases
from ..batching import Problem
from ..case import make_case, split_options
from ..plant import as_plant
from ..robust import RobustBatch, plant_family, tune_robust_batch
from ..rules import simc_pi
from ..runner import tune_problems
from ..table import write_csv
from ._common import markdown, pyplot, search_options

__all__ = ["run"]

TS, PO = 6.0, 5.0
FOPDT_RATIOS = (0.2, 0.5, 1.0, 2.0)


def _families(quick: bool):
    gain = plant_family("k/(s+1)^3", k=(0.6, 1.4), points=3)
    lag = plant_family("1/((T*s+1)*(s+1)^2)", T=(0.3, 3.0), points=2 if quick else 4)
    return [("gain +-40 %", gain, 1), ("lag T 0.3..3", lag, 0 if quick else 1)]


def _evaluate_families(member_cases, gains) -> list[list[Any]]:
    """Every family's member cases under that family's ``(Kp, Ki, Kd)``, evaluated in one call
    (one compiled batch, not one per family); the results split back per family."""
    flat = evaluate_cases(
        [case for cases in member_cases for case in cases],
        np.concatenate(
            [np.tile(g, (len(cases), 1)) for cases, g in zip(member_cases, gains, strict=True)]
        ),
    )
    results, start = [], 0
    for cases in member_cases:
        results.append([flat[i] for i in range(start, start + len(cases))])
        start += len(cases)
    return results


def _worst(results, key: str) -> float:
    return float(max(getattr(r, key) for r in results))


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Robust vs nominal (a) and vs SIMC (b); write ``robust.csv``, ``robust_fopdt.csv``,
    ``robust.png`` and ``robust_fopdt.png``."""
    os.makedirs(out_dir, exist_ok=True)
    options = split_options(search_options(quick))
    families = _families(quick)
    robust = tune_robust_batch([f for _, f, _ in families], TS, PO, "PID", **search_options(quick))
    nominal = tune_cases([make_case(f[n], TS, PO, "PID") for _, f, n in families], options)
    member_cases = [[make_case(p, TS, PO, "PID") for p in family] for _, family, _ in families]
    nominal_gains = [(base.kp, base.ki, base.kd) for base in nominal]
    rows, shown = [], []
    for (name, _, _), design, base, applied in zip(
        families, robust, nominal, _evaluate_families(member_cases, nominal_gains), strict=True
    ):
        for label, members, gains in (
            ("robust (worst case)", design.members, design),
            ("nominal design", applied, base),
        ):
            rows.append(
                {
                    "family": name,
                    "design": label,
                    "kp": gains.kp,
                    "ki": gains.ki,
                    "kd": gains.kd,
                    "worst_objective": _worst(members, "objective"),
                    "worst_iae": _worst(members, "iae"),
                    "worst_settling_time": _worst(members, "settling_time"),
                    "worst_overshoot": _worst(members, "overshoot"),
                    "worst_ms": _worst(members, "ms"),
                    "all_stable": all(m.stable for m in members),
                }
            )
        shown.append((name, design.members, applied))
    fopdt = _fopdt(quick, options)
    files = [
        write_csv(os.path.join(out_dir, "robust.csv"), rows),
        write_csv(os.path.join(out_dir, "robust_fopdt.csv"), fopdt),
        _figure(shown, os.path.join(out_dir, "robust.png")),
        _fopdt_figure(fopdt, os.path.join(out_dir, "robust_fopdt.png")),
    ]
    keys = [
        "family",
        "design",
        "kp",
        "ki",
        "kd",
        "worst_objective",
        "worst_settling_time",
        "worst_overshoot",
        "worst_ms",
    ]
    fopdt_keys = [
        "nominal_ratio",
        "design",
        "kp",
        "ki",
        "worst_objective",
        "worst_iae",
        "worst_overshoot",
        "worst_ms",
    ]
    text = (
        f"Robust (worst-case) designs, PID, Ts = {TS} s, PO = {PO} %, against the nominal "
        "plant's design applied to every member:\n\n"
        + markdown(rows, keys)
        + "\n\nFOPDT families e^{-Ls}/(s+1), L +-50 % around L/T, PI: robust vs SIMC "
        "(tau_c = L) of the nominal plant:\n\n" + markdown(fopdt, fopdt_keys)
    )
    return {"rows": rows, "fopdt": fopdt, "files": files, "text": text}


def _fopdt(quick: bool, options) -> list[dict[str, Any]]:
    """The FOPDT rows: every ratio's family with its own spec, robust designs in one call and
    the SIMC designs evaluated in one more (one compiled batch each, not one per ratio)."""
    ratios = FOPDT_RATIOS[:2] if quick else FOPDT_RATIOS
    families = [plant_family("exp(-L*s)/(s+1)", L=(0.5 * r, 1.5 * r), points=3) for r in ratios]
    specs = [3.0 * (1.0 + r) for r in ratios]  # Ts = 3 (T + L) of the nominal plant
    member_cases = [
        tuple(make_case(p, ts, 2.0, "PI") for p in family)
        for family, ts in zip(families, specs, strict=True)
    ]
    problems = [Problem(cases, "max", (1.0 / len(cases),) * len(cases)) for cases in member_cases]
    designs = RobustBatch(tune_problems(problems, options))
    simc_gains = [simc_pi(as_plant(f"exp(-{ratio}*s)/(s+1)")) for ratio in ratios]
    simc_runs = _evaluate_families(member_cases, [(kp, ki, 0.0) for kp, ki in simc_gains])
    rows = []
    for ratio, ts, design, (kp, ki), simc in zip(
        ratios, specs, designs, simc_gains, simc_runs, strict=True
    ):
        for label, members, gains in (
            ("robust", design.members, (design.kp, design.ki)),
            ("SIMC nominal", simc, (kp, ki)),
        ):
            rows.append(
                {
                    "nominal_ratio": ratio,
                    "ts": ts,
                    "design": label,
                    "kp": gains[0],
                    "ki": gains[1],
                    "worst_iae": _worst(members, "iae"),
                    "worst_objective": _worst(members, "objective"),
                    "worst_overshoot": _worst(members, "overshoot"),
                    "worst_ms": _worst(members, "ms"),
                }
            )
    return rows


def _figure(shown, path: str) -> str:
    plt = pyplot()
    figure, axes = plt.subplots(len(shown), 2, figsize=(11, 3.3 * len(shown)), squeeze=False)
    for row, (name, robust, nominal) in zip(axes, shown, strict=True):
        for axis, members, title in ((row[0], robust, "robust"), (row[1], nominal, "nominal")):
            axis.plot(members[0].t, members[0].y_target, "k--", lw=1, label="target")
            for member in members:
                axis.plot(member.t, member.y, lw=1.1, label=member.name)
            axis.set(title=f"{name}: {title} design", xlabel="t (s)", ylabel="y")
            axis.legend(fontsize=6)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def _fopdt_figure(rows, path: str) -> str:
    plt = pyplot()
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for design in ("robust", "SIMC nominal"):
        block = [r for r in rows if r["design"] == design]
        ratios = [r["nominal_ratio"] for r in block]
        left.plot(ratios, [r["worst_iae"] for r in block], "o-", label=design)
        right.plot(ratios, [r["worst_ms"] for r in block], "o-", label=design)
    left.set(xscale="log", xlabel="nominal L/T", ylabel="worst member IAE", title="FOPDT, L +-50 %")
    right.set(xscale="log", xlabel="nominal L/T", ylabel="worst member Ms")
    left.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
