"""Wall time of tune_cases with 1 and with N worker processes, side by side in one run.

    python benchmarks/workers.py [--cases 1024] [--workers 2]

Cases are set (a) of throughput.py (the paper's plants x a Ts/PO grid). Each configuration runs
in a fresh process tree with no persistent compilation cache, so compiles are included (every
worker compiles its own programs). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ["SOSTIAE_JAX_CACHE_DIR"] = ""  # measure compiles honestly, also in the workers

sys.path.insert(0, os.path.dirname(__file__))
from throughput import set_a  # noqa: E402

import sostiae_jax as sj  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=1024)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cases = set_a(args.cases)
    rows = []
    for workers in (1, args.workers):
        t0 = time.perf_counter()
        batch = sj.tune_cases(cases, workers=workers)
        seconds = time.perf_counter() - t0
        rows.append((workers, seconds, float(sum(batch.objective))))
    print(f"{len(cases)} cases, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d')}\n")
    print("| workers | seconds (compiles incl.) | s/case | speed-up | sum of objectives |")
    print("|---|---|---|---|---|")
    for workers, seconds, total in rows:
        print(
            f"| {workers} | {seconds:.1f} | {seconds / len(cases):.4f} | "
            f"{rows[0][1] / seconds:.2f}x | {total:.6f} |"
        )


if __name__ == "__main__":
    main()
