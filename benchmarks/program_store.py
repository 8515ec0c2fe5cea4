"""The program store on against off, whole tune-batch processes side by side (issue 15).

    python benchmarks/program_store.py                 # sets a and b, 2 rounds (~8 min)
    python benchmarks/program_store.py --sets a --repeat 3

Per round and set, for the store on and then off (``SOSTIAE_JAX_PROGRAM_STORE=0``), each with a
cache directory of its own that starts empty: one ``sostiae-jax tune-batch`` process (cold:
JAX's persistent cache and the store empty), then two more on what it left (warm). A process is
timed from the outside (interpreter start, import, compiles, CSV), as ``throughput.py`` does
(its sets and its ``whole_process``). The store lives in ``programs/`` of the cache directory
(``sostiae_jax._setup.program_store``); with it, a warm process loads the package's compiled
programs instead of tracing and lowering them before JAX's cache answers. Prints a markdown
table and, per process, the sum of the objectives (equal with and without the store).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from throughput import rows_a, rows_b, whole_process, write_csv  # noqa: E402


def _objectives(path: str) -> float:
    with open(path + ".out.csv", newline="") as file:
        return sum(float(row["objective"]) for row in csv.DictReader(file))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=["a", "b"], choices=["a", "b"])
    parser.add_argument("--repeat", type=int, default=2, help="rounds of on and off")
    args = parser.parse_args()
    work = tempfile.mkdtemp(prefix="sostiae-store-")
    table = []
    for name in args.sets:
        path = os.path.join(work, f"set-{name}.csv")
        write_csv(rows_a() if name == "a" else rows_b(), path)
        for _ in range(args.repeat):
            for mode in ("on", "off"):
                os.environ["SOSTIAE_JAX_PROGRAM_STORE"] = "1" if mode == "on" else "0"
                cache = tempfile.mkdtemp(dir=work)
                times = [whole_process(path, cache) for _ in range(3)]
                row = (name, mode, times[0], times[1], times[2], _objectives(path))
                table.append(row)
                print(
                    f"set {name} store {mode}: cold {times[0]:.1f} s, warm {times[1]:.1f} / "
                    f"{times[2]:.1f} s, sum of objectives {row[5]:.6f}",
                    file=sys.stderr,
                )
    print("| set | store | process cold s | process warm s | sum of objectives |")
    print("|---|---|---|---|---|")
    for name, mode, cold, warm1, warm2, total in table:
        print(f"| {name} | {mode} | {cold:.1f} | {warm1:.1f} / {warm2:.1f} | {total:.6f} |")


if __name__ == "__main__":
    main()
