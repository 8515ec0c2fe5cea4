"""What each option of issue 11 costs when it is on, against the default path (issue 11).

    python benchmarks/features.py [--json out.json]

48 cases: the paper's three plants x Ts {2, 3, 5, 8} x PO {1, 5, 10, 20}, PID (PIDF with Tf =
Ts/50 where an option needs it). In one process, for each configuration: the first call
(compiles included) and the second (warm), the mean objective and the fraction of stable
results. The options change the problem, so their objectives are not comparable with the
default's; the times are.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

os.environ.setdefault("SOSTIAE_JAX_CACHE_DIR", "")

import sostiae_jax as sj  # noqa: E402

PLANTS = ("1/(s+1)", "1/(s+1)^2", "1/(s+1)^3")
TS = (2.0, 3.0, 5.0, 8.0)
PO = (1.0, 5.0, 10.0, 20.0)

CONFIGS: dict[str, dict] = {
    "default (IAE)": {},
    "criterion=ise": {"criterion": "ise"},
    "criterion=itae": {"criterion": "itae"},
    "load_weight=1": {"load_weight": 1.0},
    "setpoint_weight=0.5, derivative_weight=0": {"setpoint_weight": 0.5, "derivative_weight": 0.0},
    "ms_max=1.6": {"ms_max": 1.6},
    "mt_max=1.2": {"mt_max": 1.2},
    "u_max=5 (derivative_weight=0)": {"u_max": 5.0, "derivative_weight": 0.0},
    "PIDF noise_max=20": {"structure": "PIDF", "noise_max": 20.0},
    "sample_time=Ts/50": {"sample_time": "ts/50"},
}


def cases(options: dict) -> list[sj.Case]:
    out = []
    for plant in PLANTS:
        for ts in TS:
            for po in PO:
                kwargs = dict(options)
                structure = kwargs.pop("structure", "PID")
                if structure == "PIDF":
                    kwargs["tf"] = ts / 50
                if kwargs.get("sample_time") == "ts/50":
                    kwargs["sample_time"] = ts / 50
                out.append(sj.make_case(plant, ts, po, structure, **kwargs))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json")
    args = parser.parse_args()
    rows = []
    for label, options in CONFIGS.items():
        batch = cases(options)
        t0 = time.perf_counter()
        sj.tune_cases(batch)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        results = sj.tune_cases(batch)
        second = time.perf_counter() - t0
        rows.append(
            {
                "config": label,
                "first_call_s": first,
                "second_call_s": second,
                "mean_objective": float(np.mean(results.objective)),
                "stable": float(np.mean(results.stable)),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]["second_call_s"]
    print(
        f"\n{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}, "
        f"{len(cases({}))} cases\n"
    )
    print("| configuration | 1st call s | 2nd call s | x default (2nd) | stable |")
    print("|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['config']} | {row['first_call_s']:.1f} | {row['second_call_s']:.2f} | "
            f"{row['second_call_s'] / base:.2f} | {row['stable']:.2f} |"
        )
    if args.json:
        with open(args.json, "w") as stream:
            json.dump(rows, stream, indent=2)


if __name__ == "__main__":
    main()
