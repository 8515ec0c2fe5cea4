"""Throughput of tune_cases against the SciPy port of the paper (benchmarks/baseline.py).

    python benchmarks/throughput.py [--sample 16] [--sizes 1 16 256 4096 16384] [--json out.json]

Case set (a): the paper's three plants x an 8 x 11 Ts/PO grid (Ts 1.5..10 s, PO 0.5..20 %),
the first 256 cases. Case set (b): the plant family of experiments.plant_family (dead time,
non-minimum-phase zeros, an integrator, a lightly damped pair, orders up to 8) x PO in {2, 10}.
For each set: wall time of one batched call with compiles (a cold process, no persistent cache)
and again without, the baseline's time on a seeded random sample of cases (extrapolated per
case), the ratio, and quality: the fraction of sampled cases where our objective <= the
baseline's x 1.001, and the worst relative gap. ``--sizes`` times batches of set (a) cases,
each in a fresh process, with its peak resident memory. Prints markdown and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

os.environ.setdefault("SOSTIAE_JAX_CACHE_DIR", "")  # measure compiles honestly

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
import baseline  # noqa: E402

import sostiae_jax as sj  # noqa: E402
from sostiae_jax.experiments.plant_family import family  # noqa: E402
from sostiae_jax.rules import half_rule  # noqa: E402


def set_a(count: int = 256) -> list[sj.Case]:
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    specs = [(ts, po) for ts in np.linspace(1.5, 10, 8) for po in np.linspace(0.5, 20, 11)]
    cases = [sj.make_case(p, ts, po) for p in plants for ts, po in specs]
    while len(cases) < count:
        cases = cases + cases
    return cases[:count]


def set_b() -> list[sj.Case]:
    cases = []
    for name, plant in family():
        structure = "PID" if plant.delay == 0.0 else "PI"
        for po in (2.0, 10.0):
            try:
                model = half_rule(plant)
                ts = 3.0 * (model.time_constant + model.delay)
            except ValueError:
                ts = 30.0
            cases.append(sj.make_case(plant, ts, po, structure, name=name))
    return cases


def _baseline(case: sj.Case, restarts: int) -> dict:
    return baseline.tune_case(
        case.plant.num,
        case.plant.den,
        case.ts,
        case.po,
        case.structure,
        case.tf,
        case.plant.delay,
        restarts=restarts,
    )


def measure(name: str, cases: list[sj.Case], sample: int, seed: int = 0) -> dict:
    t0 = time.perf_counter()
    sj.tune_cases(cases)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    ours = sj.tune_cases(cases)
    warm = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    picked = sorted(rng.choice(len(cases), size=min(sample, len(cases)), replace=False).tolist())
    rows = {}
    for restarts in (0, 3):
        t0 = time.perf_counter()
        results = [_baseline(cases[i], restarts) for i in picked]
        seconds = (time.perf_counter() - t0) / len(picked)
        ratio = [
            ours[i].objective / r["objective"]
            for i, r in zip(picked, results, strict=True)
            if r["stable"]
        ]
        never_worse = all(
            ours[i].stable or not r["stable"] for i, r in zip(picked, results, strict=True)
        )
        rows[restarts] = {
            "seconds_per_case": seconds,
            "quality_fraction": float(np.mean(np.array(ratio) <= 1.001)) if ratio else None,
            "worst_relative_gap": float(max(ratio) - 1.0) if ratio else None,
            "stable_baseline_cases_we_lost": 0 if never_worse else 1,
        }
    per_case = warm / len(cases)
    return {
        "set": name,
        "cases": len(cases),
        "sampled": len(picked),
        "ours_seconds_cold": cold,
        "ours_seconds_warm": warm,
        "ours_compile_seconds": cold - warm,
        "ours_cases_per_second_warm": len(cases) / warm,
        "ours_cases_per_second_cold": len(cases) / cold,
        "baseline": rows,
        "speedup_warm": rows[0]["seconds_per_case"] / per_case,
        "speedup_cold": rows[0]["seconds_per_case"] / (cold / len(cases)),
        "speedup_warm_vs_restarts": rows[3]["seconds_per_case"] / per_case,
        "ours_stable_fraction": float(np.mean(ours.stable)),
    }


def scaling_one(size: int) -> dict:
    cases = set_a(size)
    t0 = time.perf_counter()
    sj.tune_cases(cases)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MiB on Linux
    return {
        "size": size,
        "seconds": seconds,
        "seconds_per_case": seconds / size,
        "peak_rss_mib": peak,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sample", type=int, default=16)
    parser.add_argument("--sizes", type=int, nargs="*", default=[1, 16, 256, 4096, 16384])
    parser.add_argument("--json", default="benchmarks/throughput.json")
    parser.add_argument("--scaling-one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.scaling_one:
        print(json.dumps(scaling_one(args.scaling_one)))
        return
    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or ''}",
        "date": time.strftime("%Y-%m-%d"),
        "sets": [
            measure("a: paper plants x Ts/PO grid", set_a(), args.sample),
            measure("b: mixed family", set_b(), args.sample),
        ],
        "scaling": [],
    }
    for size in args.sizes:
        run = subprocess.run(
            [sys.executable, __file__, "--scaling-one", str(size)],
            capture_output=True,
            text=True,
            check=True,
        )
        report["scaling"].append(json.loads(run.stdout.strip().splitlines()[-1]))
    with open(args.json, "w") as stream:
        json.dump(report, stream, indent=2)
    print(f"machine: {report['machine']}; date {report['date']}\n")
    print(
        "| set | cases | ours s (compile incl.) | ours s (warm) | compile s | ours cases/s | "
        "baseline s/case | speed-up warm | speed-up cold | vs 3 restarts | quality <= x1.001 | "
        "worst gap |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s in report["sets"]:
        b = s["baseline"][0]
        print(
            f"| {s['set']} | {s['cases']} | {s['ours_seconds_cold']:.1f} | "
            f"{s['ours_seconds_warm']:.1f} | {s['ours_compile_seconds']:.1f} | "
            f"{s['ours_cases_per_second_warm']:.2f} | "
            f"{b['seconds_per_case']:.3f} | {s['speedup_warm']:.1f}x | {s['speedup_cold']:.1f}x"
            f" | {s['speedup_warm_vs_restarts']:.1f}x | {b['quality_fraction']} | "
            f"{b['worst_relative_gap']:.2e} |"
        )
    print("\n| batch | seconds (compile incl.) | s/case | peak RSS (MiB) |\n|---|---|---|---|")
    for row in report["scaling"]:
        print(
            f"| {row['size']} | {row['seconds']:.1f} | {row['seconds_per_case']:.3f} | "
            f"{row['peak_rss_mib']:.0f} |"
        )


if __name__ == "__main__":
    main()
