"""Where a cold first call spends its time, thread by thread (issue 15).

    python benchmarks/cold_timeline.py            # set (a), one fresh process, empty caches
    python benchmarks/cold_timeline.py --set b

One fresh process with an empty compile cache and program store runs ``tune_cases`` once on
set (a) (or b) of ``throughput.py``. Inside it, timers record on which thread and when each of
the package's programs is made ready (traced, lowered and compiled, or loaded:
``_setup._Program._load_or_compile``), when a thread waits for a program another thread is
making ready, and when the search's stages run (screen, refinement, ranking, polish, report).
The script prints each thread's intervals in order, from the call's start, and per thread its
busy and waiting time: a gap in the main thread while the compile-ahead thread still compiles
is time the call loses to the order of the compiles. A second table sums, over all threads,
the seconds of the compile-side work: XLA's compiles, tracing and lowering (JAX's monitoring
events), and the program store's own costs (the custom-call scan of the lowered text,
serialising, loading a program back, writing JAX's persistent cache). Run it for two checkouts
(``cd /tmp && PYTHONPATH=/tmp/other python /path/to/benchmarks/cold_timeline.py``: outside a
checkout, whose directory would come first on the path) to compare. Prints markdown.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

CHILD = r"""
import json, os, sys, threading, time
sys.path.insert(0, sys.argv[2])
import sostiae_jax as sj
import sostiae_jax._setup as setup
import sostiae_jax.runner as runner
import sostiae_jax.search as search
import throughput

events = []  # (thread, what, start, end)
lock = threading.Lock()
costs = {}  # what -> seconds, summed over threads

def cost(what, seconds):
    with lock:
        costs[what] = costs.get(what, 0.0) + seconds

import jax
import jax.monitoring as monitoring
from jax.experimental import serialize_executable
from jax._src import compilation_cache

EVENTS = {
    "/jax/core/compile/backend_compile_duration": "XLA compile",
    "/jax/core/compile/jaxpr_trace_duration": "tracing",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lowering",
}
monitoring.register_event_duration_secs_listener(
    lambda name, secs, **kw: cost(EVENTS[name], secs) if name in EVENTS else None
)

def note(what, start):
    with lock:
        events.append((threading.current_thread().name, what, start, time.perf_counter()))

# wrap owner.attribute: each call ends with record(label, start) (label may be a function of
# the call's arguments)
def timed(owner, attribute, label, record=note):
    original = getattr(owner, attribute)
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            record(label(*args) if callable(label) else label, start)
    setattr(owner, attribute, wrapper)

def costed(what, start):
    cost(what, time.perf_counter() - start)

timed(serialize_executable, "serialize", "store: serialise", costed)
timed(serialize_executable, "deserialize_and_load", "store: load a program", costed)
timed(compilation_cache, "put_executable_and_time", "JAX's cache: write", costed)
timed(jax.stages.Lowered, "as_text", "store: custom-call scan (lowered text)", costed)

original_load = setup._Program._load_or_compile
def load_or_compile(self, store, key, *args, **kwargs):
    start = time.perf_counter()
    try:
        return original_load(self, store, key, *args, **kwargs)
    finally:
        note("compile " + self._name.rsplit(".", 1)[-1], start)
setup._Program._load_or_compile = load_or_compile

original_ready = setup._Program._ready
def ready(self, store, key, *args, **kwargs):
    start = time.perf_counter()
    first = key not in self._loaded
    try:
        return original_ready(self, store, key, *args, **kwargs)
    finally:
        if first and time.perf_counter() - start > 0.005:
            note("ready " + self._name.rsplit(".", 1)[-1], start)
setup._Program._ready = ready

timed(runner, "make_chunk", "make_chunk")
timed(runner, "report_chunk", "report")
timed(search, "refine", lambda chunk, role, *a: "polish" if role == "report" else "refine")
timed(search, "objective_values", lambda chunk, role, *a: f"objective values ({role})")
if hasattr(search, "report_values"):  # (checkouts before c831a84 rank by objective_values)
    timed(search, "report_values", "ranking")
if hasattr(search, "search_values"):  # (and before 9f0a865 screen by it)
    timed(search, "search_values", "screen")
cases = throughput._cases(throughput.SETS[sys.argv[1]][1]())
t0 = time.perf_counter()
sj.tune_cases(cases)
total = time.perf_counter() - t0
report = {"t0": t0, "total": total, "events": events, "costs": costs, "package": sj.__file__}
print(json.dumps(report))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="a", choices=["a", "b"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "SOSTIAE_JAX_CACHE_DIR": cache}
        done = subprocess.run(
            [sys.executable, "-c", CHILD, args.set, os.path.dirname(os.path.abspath(__file__))],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
    report = json.loads(done.stdout.strip().splitlines()[-1])
    t0 = report["t0"]
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; set ({args.set}), first call "
        f"{report['total']:.2f} s in a fresh process, empty caches; package "
        f"{os.path.dirname(report['package'])}\n"
    )
    print("| thread | what | from s | to s | seconds |\n|---|---|---|---|---|")
    for thread, what, start, end in sorted(report["events"], key=lambda e: (e[0], e[2])):
        print(f"| {thread} | {what} | {start - t0:.2f} | {end - t0:.2f} | {end - start:.2f} |")
    print("\n| compile-side work (summed over threads) | seconds |\n|---|---|")
    for what, seconds in sorted(report["costs"].items(), key=lambda item: -item[1]):
        print(f"| {what} | {seconds:.2f} |")


if __name__ == "__main__":
    main()
