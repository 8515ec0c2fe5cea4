"""Run one experiment alone: python experiments/design_grid.py [--out DIR] [--quick].

It calls `sostiae_jax.experiments.design_grid`, so that `sostiae-jax reproduce` can run the same
code after a plain `pip install`.
"""

import argparse

from sostiae_jax.experiments import design_grid

parser = argparse.ArgumentParser(description=(design_grid.__doc__ or "").splitlines()[0])
parser.add_argument("--out", default="results", help="output folder (default ./results)")
parser.add_argument("--quick", action="store_true", help="the small form the tests run")
args = parser.parse_args()
summary = design_grid.run(args.out, quick=args.quick)
print(summary["text"])
print("wrote", ", ".join(summary["files"]))
