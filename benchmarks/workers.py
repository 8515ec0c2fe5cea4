"""Wall time of tune_cases in one process, on local workers and on a Dask LocalCluster, side by
side in one run.

    python benchmarks/workers.py [--cases 1024] [--workers 2]

Cases are set (a) of throughput.py (the paper's plants x a Ts/PO grid, repeated to
``--cases``). Each configuration runs in a fresh process (tree) with no persistent compilation
cache, so compiles are included, and every worker compiles its own programs:

- ``serial``: ``tune_cases(cases)`` in this process;
- ``workers=N``: ``tune_cases(cases, workers=N)``, the package's own pool of spawned processes
  (started inside the call, so its start is in the time);
- ``dask N``: ``tune_cases(cases, executor=client.get_executor(pure=False))`` on a
  ``LocalCluster(n_workers=N, threads_per_worker=1)``, whose start is timed apart.

Prints a markdown table with the machine, the date, each configuration's wall time (the best
of ``--repeat`` runs, taken in turn), the CPU time of its whole process tree (every process
compiles its own programs) and the load average before it (other work on the machine slows
the wall times). The sum of the objectives shows that every configuration found the same gains
(the chunks are the same).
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

os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""  # measure compiles honestly, also in the workers


def _cpu() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as stream:
            for line in stream:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError, AttributeError):
        return float("nan")


def run_one(kind: str, count: int, workers: int) -> dict:
    """One configuration, in this (fresh) process."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from throughput import set_a

    import sostiae_jax as sj

    cases = set_a(count)
    start = 0.0
    t0 = time.perf_counter()
    if kind == "serial":
        batch = sj.tune_cases(cases)
    elif kind == "local":
        batch = sj.tune_cases(cases, workers=workers)
    else:
        import distributed

        cluster = distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            env={"JAX_PLATFORMS": "cpu", "SOSTIAE_JAX_CACHE_DIR": ""},
            silence_logs=40,
        )
        client = distributed.Client(cluster)
        client.wait_for_workers(workers)
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        batch = sj.tune_cases(cases, executor=client.get_executor(pure=False))
    seconds = time.perf_counter() - t0
    if kind == "dask":
        client.close()
        cluster.close()
    return {
        "seconds": seconds,
        "start": start,
        "objective": float(sum(batch.objective)),
        "successful": sum(r.status == sj.Status.SUCCESSFUL for r in batch),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=1024)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=1, help="runs of each, taken in turn")
    parser.add_argument("--run", choices=["serial", "local", "dask"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.run:
        print(json.dumps(run_one(args.run, args.cases, args.workers)))
        return
    import distributed
    import jax

    configurations = (
        ("serial", "one process"),
        ("local", f"workers={args.workers}"),
        ("dask", f"Dask LocalCluster, {args.workers} workers x 1 thread"),
    )
    runs: dict[str, list[dict]] = {kind: [] for kind, _ in configurations}
    for _ in range(args.repeat):
        for kind, _label in configurations:
            load = os.getloadavg()[0]
            command = [sys.executable, os.path.abspath(__file__), "--run", kind]
            command += ["--cases", str(args.cases), "--workers", str(args.workers)]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            out = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            row = json.loads(out.strip().splitlines()[-1])
            row["cpu"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            row["load"] = load
            runs[kind].append(row)
    print(
        f"{args.cases} cases of set (a), {time.strftime('%Y-%m-%d')}, {_cpu()}, "
        f"{os.cpu_count()} cores, {_memory_gib():.0f} GiB, jax {jax.__version__}, "
        f"distributed {distributed.__version__}, CPU, no persistent compilation cache, "
        f"best of {args.repeat}\n"
    )
    print(
        "| configuration | wall s (compiles incl.) | all runs, s | cluster start s | s/case "
        "| speed-up | CPU s, process tree | load before | successful | sum of objectives |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    base = min(r["seconds"] for r in runs["serial"])
    for kind, label in configurations:
        row = min(runs[kind], key=lambda r: r["seconds"])
        every = ", ".join(f"{r['seconds']:.1f}" for r in runs[kind])
        start = f"{row['start']:.1f}" if row["start"] else "-"
        print(
            f"| {label} | {row['seconds']:.1f} | {every} | {start} | "
            f"{row['seconds'] / args.cases:.4f} | {base / row['seconds']:.2f}x | "
            f"{row['cpu']:.0f} | {row['load']:.1f} | {row['successful']} | "
            f"{row['objective']:.6f} |"
        )


if __name__ == "__main__":
    main()
