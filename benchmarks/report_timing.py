"""A host stage of a tuned run, timed alone (issue 15): the report, its margins, or the chunks'
arrays.

    python benchmarks/report_timing.py                        # this checkout, set (a)
    PYTHONPATH=/tmp/other python benchmarks/report_timing.py  # another checkout's package
    python benchmarks/report_timing.py --set b --repeat 11
    python benchmarks/report_timing.py --stage make_chunk
    python benchmarks/report_timing.py --stage margins --repeat 21

A first ``tune_cases`` call on set (a) (or b) of ``throughput.py`` records the arguments of
every call of the stage: ``runner.report_chunk`` (each chunk's arrays and the gains its search
chose: arrays -> results), ``margins.margins`` (the report's batched margins of each group's
loops at their gains) or ``runner.make_chunk`` (prepared problems -> a chunk's padded arrays on
the device); the script then runs those calls again ``--repeat`` times and reports
the minimum and the median of their total, and a digest of what they made (the report: every
reported figure, objective, IAE, step figures, margins, peak control, stability, status; the
chunks: every array), so that two checkouts can be compared for speed and for identical
results. Run it for two checkouts one after the other, twice.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(__file__))


def _digest(results) -> str:
    """A hash of the reported figures of ``results`` (exact: any changed bit changes it)."""
    rows = [
        (
            r.objective,
            r.iae,
            r.settling_time,
            r.overshoot,
            r.rise_time,
            tuple(r.margins),
            r.peak_control,
            r.control_variation,
            r.load_iae,
            r.load_peak,
            r.stable,
            str(r.status),
        )
        for r in results
    ]
    return hashlib.sha256(repr(rows).encode()).hexdigest()[:16]


def _chunk_digest(chunks) -> str:
    """A hash of every array of ``chunks`` (both grids' batches of every group)."""
    import jax
    import numpy as np

    digest = hashlib.sha256()
    for chunk in chunks:
        for group in chunk.groups:
            for batch in (group.search, group.report):
                for leaf in jax.tree_util.tree_leaves((batch.arrays, batch.weights)):
                    digest.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return digest.hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--set", default="a", choices=["a", "b"])
    parser.add_argument(
        "--stage", default="report_chunk", choices=["report_chunk", "margins", "make_chunk"]
    )
    parser.add_argument("--repeat", type=int, default=7, help="timed runs of the stage")
    args = parser.parse_args()
    os.environ.setdefault("SOSTIAE_JAX_CACHE_DIR", "")
    import throughput

    import sostiae_jax as sj
    import sostiae_jax.margins
    import sostiae_jax.runner

    module = sostiae_jax.margins if args.stage == "margins" else sostiae_jax.runner
    cases = throughput._cases(throughput.SETS[args.set][1]())
    recorded = []
    original = getattr(module, args.stage)

    def recording(*call_args, **kwargs):
        recorded.append((call_args, kwargs))
        return original(*call_args, **kwargs)

    setattr(module, args.stage, recording)
    try:
        sj.tune_cases(cases)
    finally:
        setattr(module, args.stage, original)
    times = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        outputs = [original(*call_args, **kwargs) for call_args, kwargs in recorded]
        if args.stage == "make_chunk":  # the transfers are asynchronous: wait for them
            import jax

            jax.block_until_ready([[g.report.arrays for g in c.groups] for c in outputs])
        times.append(time.perf_counter() - t0)
    if args.stage == "report_chunk":
        made = f"{sum(len(report) for report in outputs)} results"
        digest = _digest([r for report in outputs for r in report])
    elif args.stage == "margins":
        made = f"margins of {sum(len(m.ms) for m in outputs)} loops"
        digest = hashlib.sha256(repr([tuple(map(tuple, m)) for m in outputs]).encode()).hexdigest()
        digest = digest[:16]
    else:
        made = f"{len(outputs)} chunks"
        digest = _chunk_digest(outputs)
    times.sort()
    print(
        f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M %Z')}; "
        f"package at {os.path.dirname(sj.__file__)}, set ({args.set}): {args.stage}, {made} "
        f"in {len(recorded)} calls; min / median of {args.repeat}: "
        f"{times[0]:.4f} / {times[len(times) // 2]:.4f} s; digest {digest}"
    )


if __name__ == "__main__":
    main()
