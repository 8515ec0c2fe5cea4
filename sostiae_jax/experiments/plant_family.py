"""Experiment 4: a plant family in the style of Astrom and Hagglund (2004), against SIMC.

First- and second-order plus dead time over a range of L/T, 1/(s+1)^n for n = 3..8, the four-pole
family 1/((s+1)(as+1)(a^2 s+1)(a^3 s+1)), non-minimum-phase (1-as)/(s+1)^3, an integrator with
lag and a lightly damped pair, all tuned with PI in one call. Each spec is set from the plant's
half-rule model (``Ts = 3 (T + L)``, PO = 2 %; 30 s for the lightly damped pair, which the rule
does not cover); SIMC PI (tau_c = L) from the same model is evaluated on the same grid.
"""

from __future__ import annotations

import math
import os
from typing import Any

from ..api import evaluate_cases, tune_cases
from ..case import make_case
from ..plant import as_plant
from ..rules import half_rule, simc_pi
from ._common import markdown, pyplot, write_csv

__all__ = ["family", "run"]


def family(quick: bool = False) -> list[tuple[str, Any]]:
    """``(name, plant)`` pairs of the test batch (a shorter list when ``quick``)."""
    items: list[tuple[str, Any]] = []
    for lag in (0.1, 1.0) if quick else (0.1, 0.3, 1.0, 3.0):
        items.append((f"e^-{lag}s/(s+1)", as_plant(([1], [1, 1]), delay=lag)))
    for lag in () if quick else (0.1, 1.0):
        items.append((f"e^-{lag}s/(s+1)^2", as_plant(([1], [1, 2, 1]), delay=lag)))
    for order in (3, 8) if quick else range(3, 9):
        items.append((f"1/(s+1)^{order}", as_plant(f"1/(s+1)^{order}")))
    for a in (0.5,) if quick else (0.2, 0.5):
        items.append((f"four-pole a={a}", as_plant(f"1/((s+1)*({a}s+1)*({a**2}s+1)*({a**3}s+1))")))
    for a in (0.5,) if quick else (0.2, 1.0, 2.0):
        items.append((f"(1-{a}s)/(s+1)^3", as_plant(f"(1-{a}*s)/(s+1)^3")))
    items.append(("1/(s(s+1)^2)", as_plant("1/(s*(s+1)^2)")))
    items.append(("1/(s^2+0.2s+1)", as_plant("1/(s^2+0.2*s+1)")))
    return items


def _spec(plant) -> float:
    try:
        model = half_rule(plant)
    except ValueError:
        return 30.0
    return 3.0 * (model.time_constant + model.delay)


def run(out_dir: str = "results", quick: bool = False) -> dict[str, Any]:
    """Tune the family and SIMC; write ``plant_family.csv`` and ``plant_family.png``."""
    os.makedirs(out_dir, exist_ok=True)
    items = family(quick)
    cases = [make_case(plant, _spec(plant), 2.0, "PI", name=name) for name, plant in items]
    ours = tune_cases(cases)
    simc_cases: list[Any] = []
    simc_gains: list[tuple[float, float, float]] = []
    simc_index: dict[int, int] = {}
    for index, (case, (_, plant)) in enumerate(zip(cases, items, strict=True)):
        try:
            kp, ki = simc_pi(plant)
        except ValueError:
            continue
        simc_index[index] = len(simc_cases)
        simc_cases.append(case)
        simc_gains.append((kp, ki, 0.0))
    simc = evaluate_cases(simc_cases, simc_gains) if simc_cases else []
    rows = []
    for index, (case, result) in enumerate(zip(cases, ours, strict=True)):
        other = simc[simc_index[index]] if index in simc_index else None
        rows.append(
            {
                "plant": case.name,
                "ts": case.ts,
                "kp": result.kp,
                "ki": result.ki,
                "settling_time": result.settling_time,
                "overshoot": result.overshoot,
                "iae": result.iae,
                "status": result.status.label,
                "simc_kp": other.kp if other else None,
                "simc_ki": other.ki if other else None,
                "simc_settling_time": other.settling_time if other else None,
                "simc_overshoot": other.overshoot if other else None,
                "simc_iae": other.iae if other else None,
                "_ours": result,
                "_simc": other,
            }
        )
    files = [
        write_csv(os.path.join(out_dir, "plant_family.csv"), rows),
        _figure(rows, os.path.join(out_dir, "plant_family.png")),
    ]
    keys = [
        "plant",
        "ts",
        "kp",
        "ki",
        "settling_time",
        "overshoot",
        "iae",
        "simc_kp",
        "simc_ki",
        "simc_settling_time",
        "simc_overshoot",
        "simc_iae",
    ]
    text = "Plant family, PI, PO = 2 %, Ts = 3 (T + L) of the half-rule model:\n\n" + markdown(
        rows, keys
    )
    return {"rows": rows, "files": files, "text": text}


def _figure(rows, path: str) -> str:
    plt = pyplot()
    columns = 4
    lines = math.ceil(len(rows) / columns)
    figure, axes = plt.subplots(lines, columns, figsize=(3.2 * columns, 2.3 * lines), squeeze=False)
    for axis, row in zip(axes.ravel(), rows, strict=False):
        ours = row["_ours"]
        axis.plot(ours.t, ours.y_target, "k--", lw=0.9)
        axis.plot(ours.t, ours.y, lw=1.4, label="sostiae-jax")
        if row["_simc"] is not None:
            axis.plot(row["_simc"].t, row["_simc"].y, lw=1.0, label="SIMC")
        axis.set_title(row["plant"], fontsize=9)
        axis.tick_params(labelsize=7)
    for axis in axes.ravel()[len(rows) :]:
        axis.axis("off")
    axes[0, 0].legend(fontsize=7)
    figure.suptitle("PI step responses: target (dashed), sostiae-jax, SIMC")
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path
