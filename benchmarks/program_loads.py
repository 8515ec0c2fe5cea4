"""What loading the program store costs a warm process, program by program (issue 15).

    python benchmarks/program_loads.py            # sets a and b of throughput.py
    python benchmarks/program_loads.py --sets b

For each set: one ``tune-batch`` process fills an empty cache directory (its ``programs/``
store), then a fresh process loads every stored program the way the store does (unpickle, then
``deserialize_executable`` of the XLA CPU client) and reports each file's size and load time,
and the total. The files are read first, so the times are the deserialisation, not the disk.
Prints markdown.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(__file__))

CHILD = r"""
import glob, io, os, pickle, sys, time
import jax
from jax._src.lax import linalg
from jax.experimental import serialize_executable

import sostiae_jax  # its XLA options, as in a tune-batch process

if hasattr(linalg, "initialize_lapack"):
    linalg.initialize_lapack()  # as the store does before loading a program that calls LAPACK
backend = jax.devices()[0].client
for path in sorted(glob.glob(os.path.join(sys.argv[1], "*.program"))):
    with open(path, "rb") as file:
        payload, _, _ = pickle.load(file)
    start = time.perf_counter()
    # the unpickler of serialize_executable.deserialize_and_load, without its argument tree
    unpickler = serialize_executable._JaxPjrtUnpickler(io.BytesIO(payload), backend)
    executable, _, _ = unpickler.load()
    executable.load()
    print(os.path.getsize(path), time.perf_counter() - start)
"""


def measure(name: str) -> list[tuple[int, float]]:
    import throughput

    rows = throughput.SETS[name][1]()
    with tempfile.TemporaryDirectory() as tmp:
        csv_path = os.path.join(tmp, "cases.csv")
        throughput.write_csv(rows, csv_path)
        cache = os.path.join(tmp, "cache")
        env = dict(os.environ, SOSTIAE_JAX_CACHE_DIR=cache)
        subprocess.run(
            [
                sys.executable,
                "-m",
                "sostiae_jax",
                "tune-batch",
                csv_path,
                "-o",
                os.path.join(tmp, "out.csv"),
            ],
            env=env,
            check=True,
            capture_output=True,
        )
        done = subprocess.run(
            [sys.executable, "-c", CHILD, os.path.join(cache, "programs")],
            env=env,
            check=True,
            capture_output=True,
            text=True,
        )
    return [
        (int(size), float(seconds))
        for size, seconds in (line.split() for line in done.stdout.splitlines())
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="*", default=["a", "b"], choices=["a", "b"])
    args = parser.parse_args()
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{time.strftime('%Y-%m-%d %H:%M %Z')}\n"
    )
    print("| set | programs | MB in all | load s in all | ms per program (min-max) | ms per MB |")
    print("|---|---|---|---|---|---|")
    for name in args.sets:
        loads = measure(name)
        size = sum(s for s, _ in loads) / 1e6
        total = sum(t for _, t in loads)
        each = [t * 1e3 for _, t in loads]
        print(
            f"| {name} | {len(loads)} | {size:.1f} | {total:.2f} | "
            f"{min(each):.0f}-{max(each):.0f} | {total * 1e3 / size:.0f} |"
        )


if __name__ == "__main__":
    main()
