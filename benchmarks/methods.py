"""Gauss-Newton against optax on the same cases: quality and time, side by side.

    python benchmarks/methods.py                # both sets, the three methods below
    python benchmarks/methods.py --optimizers   # also: candidate optax optimizers (paper set)

Sets: *paper*, the paper's three plants 1/(s+1)^n (n = 1..3) x Ts in {2, 2.5, 4} s x PO in
{1, 5} % (18 cases, ideal PID); *mixed*, seven plants of different kinds (dead time, a
right-half-plane zero, an integrator, a lightly damped pair, an unstable pole, fourth order;
PI, PID and PIDF). Methods: ``gauss-newton`` (the default search), ``optax`` (``method="optax"``
on the built-in IAE) and ``optax fn`` (a custom objective ``fn = trapezoid(|y_target - y|,
t)``, the same IAE, through the custom path). Each runs twice in one process: *cold* (compiles
included, no persistent cache) and *warm*. Quality is each case's objective over the
Gauss-Newton one (``<= 1.01``: within 1 %). Prints markdown with the machine and the date.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import time

os.environ.setdefault("SOSTIAE_JAX_CACHE_DIR", "")  # measure compiles honestly

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import sostiae_jax as sj  # noqa: E402

MIXED = [  # (plant, Ts, PO, structure, tf)
    ("exp(-0.3*s)/(s+1)", 3.0, 2.0, "PI", None),
    ("exp(-0.5*s)/(s+1)^2", 6.0, 2.0, "PID", None),
    ("(1-0.5*s)/(s+1)^3", 8.0, 2.0, "PIDF", 0.1),
    ("1/(s*(s+1))", 6.0, 5.0, "PIDF", 0.1),
    ("1/(s^2+0.4*s+1)", 8.0, 2.0, "PID", None),
    ("1/(s+1)^4", 10.0, 2.0, "PIDF", 0.1),
    ("exp(-0.2*s)/(s-1)", 4.0, 10.0, "PIDF", 0.05),
]


def paper_set() -> list[sj.Case]:
    plants = [([1], [1, 1]), ([1], [1, 2, 1]), ([1], [1, 3, 3, 1])]
    return [sj.make_case(p, ts, po) for p in plants for ts in (2.0, 2.5, 4.0) for po in (1.0, 5.0)]


def mixed_set() -> list[sj.Case]:
    return [sj.make_case(p, ts, po, s, tf=tf, name=p) for p, ts, po, s, tf in MIXED]


def iae(t, y, u, y_target):
    """The built-in IAE as a custom objective."""
    return jnp.trapezoid(jnp.abs(y_target - y), t)


def run(cases: list[sj.Case], options: sj.TuneOptions) -> dict:
    t0 = time.perf_counter()
    sj.tune_cases(cases, options)
    cold = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = sj.tune_cases(cases, options)
    warm = time.perf_counter() - t0
    return {"results": results, "cold": cold, "warm": warm}


def row(name: str, measured: dict, reference) -> str:
    ratio = np.array(
        [r.objective / g.objective for r, g in zip(measured["results"], reference, strict=True)]
    )
    stable = np.mean([r.stable for r in measured["results"]])
    return (
        f"| {name} | {len(ratio)} | {measured['cold']:.1f} | {measured['warm']:.2f} | "
        f"{np.median(ratio):.5f} | {ratio.max():.4f} | {np.mean(ratio <= 1.01):.2f} | "
        f"{np.mean(ratio <= 1.001):.2f} | {stable:.2f} |"
    )


HEADER = (
    "| set / method | cases | s cold | s warm | median ratio | worst ratio | <= 1.01 | "
    "<= 1.001 | stable |\n|---|---|---|---|---|---|---|---|---|"
)


def candidates(steps: int) -> dict[str, optax.GradientTransformation]:
    """Optimizers compared for the default (``--optimizers``)."""

    def cosine(peak: float, alpha: float = 0.01):
        return optax.cosine_decay_schedule(peak, steps, alpha=alpha)

    return {
        "adam 0.05 constant": optax.adam(0.05),
        "adam cosine 0.05": optax.adam(cosine(0.05)),
        "adam cosine 0.1": optax.adam(cosine(0.1)),
        "adam cosine 0.2 (default)": optax.adam(cosine(0.2)),
        "adam cosine 0.3": optax.adam(cosine(0.3)),
        "adam exponential 0.1 -> 0.001": optax.adam(optax.exponential_decay(0.1, steps, 0.01)),
        "sgd momentum cosine 0.02, clip 1": optax.chain(
            optax.clip_by_global_norm(1.0), optax.sgd(cosine(0.02), momentum=0.9)
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--optimizers", action="store_true", help="compare optax optimizers")
    parser.add_argument("--steps", type=int, default=200)
    args = parser.parse_args()
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if "model name" in line)
    except (OSError, StopIteration):
        pass
    print(
        f"{datetime.date.today()}: {platform.node()} ({cpu}, {os.cpu_count()} cores), "
        f"jax {jax.__version__} on {jax.default_backend()}, optax {optax.__version__}, "
        f"steps={args.steps}\n"
    )
    print(HEADER)
    for name, cases in (("paper", paper_set()), ("mixed", mixed_set())):
        reference = run(cases, sj.TuneOptions())
        print(row(f"{name}: gauss-newton", reference, reference["results"]))
        for label, options in (
            ("optax", sj.TuneOptions(method="optax", steps=args.steps)),
            ("optax fn", sj.TuneOptions(objective=iae, steps=args.steps)),
        ):
            print(row(f"{name}: {label}", run(cases, options), reference["results"]), flush=True)
    if args.optimizers:
        cases = paper_set()
        reference = run(cases, sj.TuneOptions())["results"]
        print("\nOptimizers (paper set, method='optax'):\n")
        print(HEADER)
        for label, optimizer in candidates(args.steps).items():
            options = sj.TuneOptions(method="optax", optimizer=optimizer, steps=args.steps)
            print(row(label, run(cases, options), reference), flush=True)


if __name__ == "__main__":
    main()
