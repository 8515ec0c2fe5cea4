"""Throughput against the SciPy port of the paper (benchmarks/baseline.py), as issue 15 defines it.

    python benchmarks/throughput.py                       # sets a and b, scaling 4096 16384
    python benchmarks/throughput.py --sets a --sizes      # set a only, no scaling runs

Set (a): the paper's three plants x Ts in {1.5, 2, 2.5, 3, 4, 5, 7, 10} x PO in {0.5, 1, 2, 3, 5,
7, 10, 12, 15, 20, 25}, PID: 264 cases. Set (b): the 19-plant family of
``experiments/plant_family.py`` (dead time, non-minimum-phase zeros, an integrator, a lightly
damped pair, orders up to 8) x PO in {2, 10}: 38 cases, PI with dead time, PID without.

For each set, in one run of this script:

* **whole process**: ``python -m sostiae_jax tune-batch cases.csv -o out.csv`` timed from the
  outside (interpreter start, imports, compiles and the CSV included), first with an empty
  persistent compile cache (cold: ``--cold-runs`` processes, each with an empty cache of its
  own, the median reported), then twice more with the cache the first left (warm, the faster
  reported);
* **in one process** (a fresh one, no persistent cache): the first ``tune_cases`` call
  (compiles included) and ``--calls`` more (warm, the median reported), with where those calls'
  time goes on average (prepare, make_chunk, the screen, refine and polish Gauss-Newton loops,
  the other objective evaluations, report);
* **the baseline**, one case after another in this process: set (a) on 24 cases stratified
  over plants and Ts (each plant x each Ts, one PO drawn per cell from a seeded generator,
  since the port's time per case grows about 6x with Ts); set (b) on all 38 cases;
* **quality**: our objective / the baseline's on every baseline case (goal <= 1.001).

Ratios are the baseline's mean seconds per case x the number of cases / our wall time.
``--sizes`` runs batches of set (a) cases, each in a fresh process, with its peak RSS.
Prints markdown and writes JSON (``--json``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))

TS_A = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.0, 10.0)
PO_A = (0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 12.0, 15.0, 20.0, 25.0)
PLANTS_A = (([1.0], [1.0, 1.0]), ([1.0], [1.0, 2.0, 1.0]), ([1.0], [1.0, 3.0, 3.0, 1.0]))


def rows_a() -> list[dict]:
    """Set (a) as tune-batch rows (num, den, ts, po, structure), plant-major."""
    return [
        {"num": num, "den": den, "delay": 0.0, "ts": ts, "po": po, "structure": "PID"}
        for num, den in PLANTS_A
        for ts in TS_A
        for po in PO_A
    ]


def rows_b() -> list[dict]:
    """Set (b): the mixed family x PO {2, 10}, Ts = 3 (T + L) of the half-rule model."""
    from sostiae_jax.experiments.plant_family import family
    from sostiae_jax.rules import half_rule

    rows = []
    for name, plant in family():
        try:
            model = half_rule(plant)
            ts = 3.0 * (model.time_constant + model.delay)
        except ValueError:
            ts = 30.0
        for po in (2.0, 10.0):
            rows.append(
                {
                    "num": list(plant.num),
                    "den": list(plant.den),
                    "delay": plant.delay,
                    "ts": float(ts),
                    "po": po,
                    "structure": "PI" if plant.delay > 0 else "PID",
                    "name": name,
                }
            )
    return rows


def set_a(count: int = 264) -> list:
    """``count`` cases of set (a) as ``Case`` objects, repeated beyond 264 (for workers.py)."""
    rows = rows_a()
    return _cases((rows * (count // len(rows) + 1))[:count])


#: Set (c), for checks of the search's quality rather than of its speed: loops the paper's
#: plants leave out (unstable, non-minimum-phase, integrating, lightly damped, order 8, dead
#: time, time scales from 0.01 to 100 s), as ``(num, den, delay, Ts, structure)``, x PO {2, 10}.
HARD_PLANTS = [
    ([1], [1, -1], 0.2, 3.0, "PI"),  # unstable FOPDT
    ([1], [1, 1, -2], 0.0, 2.0, "PID"),  # 1/((s-1)(s+2))
    ([-1, 1], [1, 3, 3, 1], 0.0, 8.0, "PID"),  # (1-s)/(s+1)^3
    ([-2, 1], [1, 2, 1], 0.0, 12.0, "PID"),  # (1-2s)/(s+1)^2
    ([1], [1, 1, 0], 0.0, 5.0, "PID"),  # 1/(s(s+1))
    ([1], [1, 0], 0.5, 6.0, "PI"),  # e^-0.5s/s
    ([1], [1, 8, 28, 56, 70, 56, 28, 8, 1], 0.0, 30.0, "PID"),  # 1/(s+1)^8
    ([1], [1, 0.1, 1], 0.0, 20.0, "PID"),  # 1/(s^2+0.1s+1)
    ([1], [1e-6, 3e-4, 3e-2, 1], 0.0, 0.05, "PID"),  # 1/(0.01s+1)^3
    ([1], [0.01, 1], 0.01, 0.06, "PI"),  # e^-0.01s/(0.01s+1)
    ([1], [1e4, 200, 1], 0.0, 500.0, "PID"),  # 1/(100s+1)^2
    ([1], [100, 1], 30.0, 300.0, "PI"),  # e^-30s/(100s+1)
]


def rows_c() -> list[dict]:
    """Set (c): :data:`HARD_PLANTS` x PO {2, 10}."""
    return [
        {
            "num": num,
            "den": den,
            "delay": delay,
            "ts": ts,
            "po": po,
            "structure": structure,
            "name": f"c{index}",
        }
        for index, (num, den, delay, ts, structure) in enumerate(HARD_PLANTS)
        for po in (2.0, 10.0)
    ]


SETS = {
    "a": ("a: paper plants x Ts/PO grid", rows_a),
    "b": ("b: mixed family", rows_b),
    "c": ("c: hard loops (quality checks)", rows_c),
}


def baseline_sample(name: str, rows: list[dict], seed: int = 0) -> list[int]:
    """Set (a): one case per (plant, Ts) cell, its PO drawn from a seeded generator (24
    cases); set (b): every case."""
    if name != "a":
        return list(range(len(rows)))
    rng = np.random.default_rng(seed)
    picked = []
    for p in range(len(PLANTS_A)):
        for t in range(len(TS_A)):
            picked.append((p * len(TS_A) + t) * len(PO_A) + int(rng.integers(len(PO_A))))
    return picked


def write_csv(rows: list[dict], path: str) -> None:
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["num", "den", "delay", "ts", "po", "structure"])
        for row in rows:
            writer.writerow(
                [
                    " ".join(repr(float(x)) for x in row["num"]),
                    " ".join(repr(float(x)) for x in row["den"]),
                    row["delay"],
                    row["ts"],
                    row["po"],
                    row["structure"],
                ]
            )


def _cases(rows: list[dict]):
    import sostiae_jax as sj

    return [
        sj.make_case((r["num"], r["den"]), r["ts"], r["po"], r["structure"], delay=r["delay"])
        for r in rows
    ]


def whole_process(path: str, cache: str) -> float:
    """Wall seconds of one ``tune-batch`` process (start to exit)."""
    env = {**os.environ, "SOSTIAE_JAX_CACHE_DIR": cache}
    out = path + ".out.csv"
    if os.path.exists(out):
        os.remove(out)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "sostiae_jax", "tune-batch", path, "-o", out, "--no-progress"],
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return time.perf_counter() - t0


def _profiled():
    """Wrap the stages of a chunk with timers; returns the dict they add to."""
    import sostiae_jax.runner as runner
    import sostiae_jax.search as search

    spent: dict[str, float] = {}

    def timed(module, attribute, label):
        original = getattr(module, attribute)

        def wrapper(*args, **kwargs):
            key = label(*args, **kwargs) if callable(label) else label
            t0 = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                spent[key] = spent.get(key, 0.0) + time.perf_counter() - t0

        setattr(module, attribute, wrapper)

    timed(runner, "prepare", "prepare")
    timed(runner, "make_chunk", "make_chunk")
    timed(runner, "report_chunk", "report")
    timed(runner, "search_chunk", "search (total)")
    timed(
        search,
        "refine",
        lambda chunk, role, theta, iterations, *a, **k: (
            "polish (report grid)" if role == "report" else "refine (search grid)"
        ),
    )
    timed(search, "objective_values", lambda chunk, role, theta: f"objective values ({role})")
    if hasattr(search, "report_values"):  # the ranking (by the polish's program, or nested
        timed(search, "report_values", "ranking (report grid)")  # objective values (report))
    if hasattr(search, "search_values"):  # the screen (likewise by the refinement's program)
        timed(search, "search_values", "screen (search grid)")
    return spent


def in_process(name: str, calls: int = 3) -> dict:
    """First ``tune_cases`` call in this (fresh) process, then ``calls`` more (warm), with the
    warm calls' mean profile."""
    os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""
    t0 = time.perf_counter()
    import sostiae_jax as sj

    imported = time.perf_counter() - t0
    cases = _cases(SETS[name][1]())
    t0 = time.perf_counter()
    sj.tune_cases(cases)
    first = time.perf_counter() - t0
    spent = _profiled()
    warm = []
    for _ in range(calls):
        t0 = time.perf_counter()
        results = sj.tune_cases(cases)
        warm.append(time.perf_counter() - t0)
    return {
        "import_seconds": imported,
        "first_call_seconds": first,
        "second_call_seconds": float(np.median(warm)),
        "warm_call_seconds": warm,
        "profile_second_call": {key: value / calls for key, value in spent.items()},
        "objective": [r.objective for r in results],
        "stable": [bool(r.stable) for r in results],
    }


def run_baseline(rows: list[dict], picked: list[int]) -> list[dict]:
    import baseline

    out = []
    for i in picked:
        r = rows[i]
        t0 = time.perf_counter()
        result = baseline.tune_case(
            r["num"], r["den"], r["ts"], r["po"], r["structure"], 0.0, r["delay"]
        )
        out.append({**result, "index": i, "wall": time.perf_counter() - t0})
    return out


def measure(name: str, cold_runs: int = 3, calls: int = 3) -> dict:
    label, make_rows = SETS[name]
    rows = make_rows()
    work = tempfile.mkdtemp(prefix=f"throughput-{name}-")
    path = os.path.join(work, "cases.csv")
    write_csv(rows, path)
    caches = [os.path.join(work, f"xla-cache-{k}") for k in range(cold_runs)]
    cold = []
    for cache in caches:  # each cold process with an empty cache of its own
        os.makedirs(cache)
        cold.append(whole_process(path, cache))
    warm = [whole_process(path, caches[0]) for _ in range(2)]
    inside = json.loads(
        subprocess.run(
            [sys.executable, __file__, "--in-process", name, "--calls", str(calls)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.splitlines()[-1]
    )
    picked = baseline_sample(name, rows)
    base = run_baseline(rows, picked)
    per_case = float(np.mean([b["wall"] for b in base]))
    ratios = [
        inside["objective"][b["index"]] / b["objective"]
        for b in base
        if b["stable"] and b["objective"] > 0
    ]
    lost = sum(1 for b in base if b["stable"] and not inside["stable"][b["index"]])
    n = len(rows)
    seconds = {
        "process_cold": float(np.median(cold)),
        "process_cold_runs": cold,
        "process_warm": min(warm),
        "process_warm_runs": warm,
        "first_call": inside["first_call_seconds"],
        "second_call": inside["second_call_seconds"],
        "second_call_runs": inside["warm_call_seconds"],
    }
    return {
        "set": label,
        "cases": n,
        "baseline_cases": len(picked),
        "baseline_seconds_per_case": per_case,
        "baseline_seconds_per_case_range": [
            float(min(b["wall"] for b in base)),
            float(max(b["wall"] for b in base)),
        ],
        "import_seconds": inside["import_seconds"],
        "seconds": seconds,
        "speedup": {
            key: per_case * n / value for key, value in seconds.items() if not key.endswith("_runs")
        },
        "profile_second_call": inside["profile_second_call"],
        "quality_worst_ratio": float(max(ratios)) if ratios else None,
        "quality_fraction_within_1.001": float(np.mean(np.array(ratios) <= 1.001))
        if ratios
        else None,
        "stable_baseline_cases_we_lost": lost,
    }


def scaling_one(size: int) -> dict:
    os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""
    import sostiae_jax as sj

    cases = set_a(size)
    t0 = time.perf_counter()
    sj.tune_cases(cases)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # MiB on Linux
    return {"size": size, "seconds": seconds, "seconds_per_case": seconds / size, "rss": peak}


def _print(report: dict) -> None:
    print(f"machine: {report['machine']}; date {report['date']}; jax {report['jax']}\n")
    print(
        "| set | cases | baseline s/case (range; cases timed) | process cold s | process warm s "
        "| 1st call s | 2nd call s | x cold process | x warm process | x 2nd call | "
        "worst objective / baseline |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for s in report["sets"]:
        sec, x = s["seconds"], s["speedup"]
        low, high = s["baseline_seconds_per_case_range"]
        print(
            f"| {s['set']} | {s['cases']} | {s['baseline_seconds_per_case']:.3f} "
            f"({low:.2f}-{high:.2f}; {s['baseline_cases']}) | {sec['process_cold']:.1f} | "
            f"{sec['process_warm']:.1f} | {sec['first_call']:.1f} | {sec['second_call']:.2f} | "
            f"{x['process_cold']:.0f}x | {x['process_warm']:.0f}x | {x['second_call']:.0f}x | "
            f"{s['quality_worst_ratio']:.5f} |"
        )
    for s in report["sets"]:
        sec = s["seconds"]
        runs = ", ".join(
            f"{label} " + " / ".join(f"{v:.2f}" for v in sec[key])
            for label, key in (
                ("cold processes", "process_cold_runs"),
                ("warm processes", "process_warm_runs"),
                ("warm calls", "second_call_runs"),
            )
        )
        print(f"\nset {s['set']}, every run (s): {runs}")
    for s in report["sets"]:
        print(f"\nsecond call of set {s['set']}, seconds (nested: search includes the loops):")
        for key, value in sorted(s["profile_second_call"].items(), key=lambda kv: -kv[1]):
            print(f"  {key:28s} {value:7.3f}")
    if report["scaling"]:
        print("\n| batch | seconds (compile incl.) | s/case | peak RSS (MiB) |\n|---|---|---|---|")
        for row in report["scaling"]:
            print(
                f"| {row['size']} | {row['seconds']:.1f} | {row['seconds_per_case']:.4f} | "
                f"{row['rss']:.0f} |"
            )


def _processor() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="*", default=["a", "b"], choices=sorted(SETS))
    parser.add_argument("--sizes", type=int, nargs="*", default=[4096, 16384])
    parser.add_argument(
        "--json",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "throughput.json"),
        help="where the report goes (default: throughput.json beside this script)",
    )
    parser.add_argument(
        "--cold-runs", type=int, default=3, help="cold processes per set (median; default 3)"
    )
    parser.add_argument("--calls", type=int, default=3, help="warm calls (median; default 3)")
    parser.add_argument("--in-process", choices=sorted(SETS), help=argparse.SUPPRESS)
    parser.add_argument("--scaling-one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    for name in ("cold_runs", "calls"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.in_process:
        print(json.dumps(in_process(args.in_process, args.calls)))
        return
    if args.scaling_one:
        print(json.dumps(scaling_one(args.scaling_one)))
        return
    import jax

    report = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {_processor()}",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "jax": jax.__version__,
        "sets": [measure(name, args.cold_runs, args.calls) for name in args.sets],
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
    _print(report)  # first: a report that cannot be written is still on the screen
    with open(args.json, "w") as stream:
        json.dump(report, stream, indent=2)


if __name__ == "__main__":
    main()
