"""The default path's speed across versions, side by side on one machine (issues 11 and 15).

    git worktree add /tmp/sostiae-0.1 0aedb44          # the last commit before the redesign
    python benchmarks/versions.py /tmp/sostiae-0.1 .   # each checkout in its own fresh process
    python benchmarks/versions.py --cases 2048 --once /tmp/ref . /tmp/ref .
    python benchmarks/versions.py --cache /tmp/caches /tmp/ref . /tmp/ref .
    python benchmarks/versions.py --process /tmp/ref . /tmp/ref .   # whole cold processes
    python benchmarks/versions.py --calls 6 /tmp/ref . /tmp/ref .   # six warm calls each

For each checkout: set (a) of throughput.py (264 cases, PID, the default options; ``--cases N``
repeats it to N cases; ``--set b``: the 38 cases of set (b), built by the checkout under test,
which older checkouts may lack), the first call in a fresh process (compiles included) and
``--calls`` more (warm, default 1, their minimum and median; ``--once``: none), the first
call's process CPU time (and so the cores it kept busy on average), and the sum of the
objectives; ``--chunk-size N`` passes ``TuneOptions(chunk_size=N)``. No persistent compile
cache, unless ``--cache DIR``: each checkout then keeps its own in ``DIR/<n>`` (n its position
in the list's distinct checkouts), so a checkout's second run in the list meets a warm cache.
Set (a) uses only ``make_case`` and ``tune_cases``, which every version has.

``--process``: instead, one whole ``sostiae-jax tune-batch`` process per checkout on the set's
CSV, timed from the outside as ``throughput.py`` times its cold process (interpreter start,
import, compiles, the CSV out), each with an empty compile cache of its own (JAX's cache and
the program store), then one more with the caches it left (warm); the sum of the objectives is
read from the CSV they write.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile

CHILD = r"""
import json, os, sys, time
os.environ["SOSTIAE_JAX_CACHE_DIR"] = sys.argv[2]
sys.path.insert(0, sys.argv[1])
import sostiae_jax as sj
plants = [([1.0], [1.0, 1.0]), ([1.0], [1.0, 2.0, 1.0]), ([1.0], [1.0, 3.0, 3.0, 1.0])]
ts = (1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 7.0, 10.0)
po = (0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 12.0, 15.0, 20.0, 25.0)
cases = [sj.make_case(p, t, o, "PID") for p in plants for t in ts for o in po]
if sys.argv[5] == "b":  # throughput.py's set (b), built by the checkout under test
    sys.path.append(sys.argv[6])
    import throughput
    cases = throughput._cases(throughput.rows_b())
count = int(sys.argv[3]) or len(cases); cases = (cases * (count // len(cases) + 1))[:count]
options = sj.TuneOptions(chunk_size=int(sys.argv[7])) if int(sys.argv[7]) else None
c0 = time.process_time(); t0 = time.perf_counter()
r = sj.tune_cases(cases, options)
first = time.perf_counter() - t0; first_cpu = time.process_time() - c0
warm = []
for _ in range(int(sys.argv[4])):
    t0 = time.perf_counter(); r = sj.tune_cases(cases, options)
    warm.append(time.perf_counter() - t0)
print(json.dumps({"checkout": sys.argv[1], "module": sj.__file__, "first_s": first,
                  "first_cpu_s": first_cpu, "warm_s": warm,
                  "sum_objective": float(sum(x.objective for x in r))}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkouts", nargs="*", default=["."])
    parser.add_argument("--cases", type=int, default=0, help="cases, repeated (default: the set)")
    parser.add_argument("--set", default="a", choices=["a", "b"], help="throughput.py's set")
    parser.add_argument("--once", action="store_true", help="only the first call")
    parser.add_argument(
        "--calls", type=int, default=1, help="warm calls after the first (default 1)"
    )
    parser.add_argument("--cache", default="", help="a persistent compile cache per checkout")
    parser.add_argument("--chunk-size", type=int, default=0, help="TuneOptions.chunk_size")
    parser.add_argument(
        "--process", action="store_true", help="whole cold tune-batch processes instead"
    )
    args = parser.parse_args()
    if args.process:
        _processes(args)
        return
    rows = []
    distinct = list(dict.fromkeys(os.path.abspath(c) for c in args.checkouts))
    for checkout in args.checkouts:
        path = os.path.abspath(checkout)
        cache = os.path.join(args.cache, str(distinct.index(path))) if args.cache else ""
        env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
        run = subprocess.run(
            [
                sys.executable,
                "-c",
                CHILD,
                path,
                cache,
                str(args.cases),
                "0" if args.once else str(max(1, args.calls)),
                args.set,
                os.path.dirname(os.path.abspath(__file__)),
                str(args.chunk_size),
            ],
            capture_output=True,
            text=True,
            check=True,
            env=env,
            cwd="/",
        )
        rows.append(json.loads(run.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    count = args.cases or {"a": 264, "b": 38}[args.set]
    print(
        f"\nset ({args.set}), {count} cases"
        + (f", persistent caches in {args.cache}" if args.cache else "")
        + (f", chunk_size {args.chunk_size}" if args.chunk_size else "")
    )
    print(
        "\n| checkout | first call s | first call CPU s (cores) | warm calls s (min / median) "
        "| sum of objectives |\n|---|---|---|---|---|"
    )
    for row in rows:
        cpu = row.get("first_cpu_s", float("nan"))
        warm = row["warm_s"]
        timed = f"{min(warm):.2f} / {statistics.median(warm):.2f}" if warm else "-"
        print(
            f"| {row['checkout']} | {row['first_s']:.1f} | {cpu:.1f} ({cpu / row['first_s']:.2f}) "
            f"| {timed} | {row['sum_objective']:.6f} |"
        )


def _processes(args: argparse.Namespace) -> None:
    """``--process``: a cold ``tune-batch`` process per checkout, side by side."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from throughput import SETS, whole_process, write_csv

    work = tempfile.mkdtemp(prefix="versions-")
    path = os.path.join(work, "cases.csv")
    rows = SETS[args.set][1]()
    write_csv((rows * (args.cases // len(rows) + 1))[: args.cases] if args.cases else rows, path)
    print(f"set ({args.set}), {path}: tune-batch processes, cold then warm\n")
    print(
        "| checkout | package run | cold process s | warm process s | sum of objectives |\n"
        "|---|---|---|---|---|"
    )
    saved = os.environ.get("PYTHONPATH"), os.getcwd()
    os.chdir(work)  # `python -m` puts the working directory first on the path
    try:
        for n, checkout in enumerate(args.checkouts):
            os.environ["PYTHONPATH"] = os.path.abspath(os.path.join(saved[1], checkout))
            where = subprocess.run(
                [sys.executable, "-c", "import sostiae_jax; print(sostiae_jax.__file__)"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
            cache = os.path.join(work, f"cache-{n}")  # empty: JAX's cache and the program store
            seconds = whole_process(path, cache)
            warm = whole_process(path, cache)  # with the caches the cold one left
            with open(path + ".out.csv", newline="") as file:
                total = sum(float(row["objective"]) for row in csv.DictReader(file))
            print(
                f"| {checkout} | {where} | {seconds:.1f} | {warm:.2f} | {total:.6f} |", flush=True
            )
    finally:
        os.chdir(saved[1])
        if saved[0] is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved[0]


if __name__ == "__main__":
    main()
