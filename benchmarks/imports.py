"""What importing the package costs a process, module by module (issue 15).

    python benchmarks/imports.py               # 7 fresh interpreters, median of each
    python benchmarks/imports.py --repeat 15 --target /tmp/ml_dtypes-0.6.0

Each run is a fresh ``python -X importtime -c "import sostiae_jax"``; the script reports the
median wall time of the whole interpreter and the median cumulative import time of the modules
that cost the most (``ml_dtypes``, ``jax``, ``scipy.linalg``, ``numpy``, ``sostiae_jax``), with
the versions imported. ``--target DIR`` puts ``DIR`` first on ``PYTHONPATH`` (a ``pip install
--target`` of another version of a dependency), so two versions can be compared side by side:
run it with and without in one session. Prints markdown.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import subprocess
import sys
import time

MODULES = ("numpy", "ml_dtypes", "scipy.linalg", "jax", "sostiae_jax")
_LINE = re.compile(r"import time:\s+(\d+) \|\s+(\d+) \|(\s*)(\S+)")


def one_run(env: dict[str, str]) -> tuple[float, dict[str, float]]:
    """Wall seconds of one interpreter that imports the package, and each module's cumulative
    import seconds (the outermost import of it)."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import sostiae_jax"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    wall = time.perf_counter() - start
    cumulative: dict[str, float] = {}
    for line in done.stderr.splitlines():
        match = _LINE.match(line)
        if match and match.group(4) in MODULES:
            cumulative[match.group(4)] = int(match.group(2)) / 1e6
    return wall, cumulative


def versions(env: dict[str, str]) -> str:
    code = (
        "import numpy, ml_dtypes, jax, scipy;"
        "print(f'numpy {numpy.__version__}, ml_dtypes {ml_dtypes.__version__}, '"
        "f'jax {jax.__version__}, scipy {scipy.__version__}')"
    )
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=7, help="fresh interpreters (default 7)")
    parser.add_argument("--target", help="a directory put first on PYTHONPATH")
    args = parser.parse_args()
    env = dict(os.environ)
    if args.target:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [args.target, env.get("PYTHONPATH")]))
    runs = [one_run(env) for _ in range(args.repeat)]
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M %Z')}"
    )
    print(f"{versions(env)}; {args.repeat} fresh interpreters, medians\n")
    print("| what | seconds |\n|---|---|")
    wall = statistics.median(w for w, _ in runs)
    print(f"| interpreter that imports sostiae_jax (wall) | {wall:.3f} |")
    for module in MODULES:
        values = [c[module] for _, c in runs if module in c]
        if values:
            print(f"| `import {module}` (cumulative) | {statistics.median(values):.3f} |")


if __name__ == "__main__":
    main()
