"""Tune a family of first-order-plus-dead-time plants with PI and export the results as CSV.

python examples/plant_family_csv.py [OUT_DIR]
"""

import sys
from pathlib import Path

import sostiae_jax as sj

out = Path(sys.argv[1] if len(sys.argv) > 1 else "examples-out")
out.mkdir(parents=True, exist_ok=True)

delays = [0.2, 0.5, 1.0]
family = sj.tune_batch(
    [([1], [1, 1])] * len(delays),
    ts=6.0,
    po=2.0,
    structure="PI",
    delays=delays,
    names=[f"exp(-{d}s)/(s+1)" for d in delays],
)
for r in family:
    print(
        f"{r.name:>16}: Kp={r.kp:.3f} Ki={r.ki:.3f}  Ts={r.settling_time:.2f} s  "
        f"PO={r.overshoot:.2f} %  {r.status.label}"
    )
family.to_csv(str(out / "fopdt_family.csv"))
print("wrote", out / "fopdt_family.csv")
