"""Sweep a Ts/PO design grid for one plant in one call, then pick a design.

Picks the lowest-IAE design whose achieved overshoot is at most 5 % and settling time at most
3.5 s (2 % band).

    python examples/design_grid.py
"""

import numpy as np

import sostiae_jax as sj

ts, po = np.meshgrid([2.5, 3.0, 3.5], [1.0, 5.0, 10.0])
grid = sj.tune_batch(([1], [1, 2, 1]), ts=ts, po=po, structure="PID")

print(" Ts req  PO req    Kp      Ki      Kd    Ts got  PO got    IAE")
for r in grid:
    print(
        f"{r.ts:6.2f} {r.po:6.1f} {r.kp:7.3f} {r.ki:7.3f} {r.kd:7.3f} "
        f"{r.settling_time:7.2f} {r.overshoot:7.2f} {r.iae:7.4f}"
    )

ok = (grid.overshoot <= 5.0) & (grid.settling_time <= 3.5) & grid.stable
if ok.any():
    best = grid[int(np.argmin(np.where(ok, grid.iae, np.inf)))]
    print(
        f"\nchosen: Ts={best.ts} PO={best.po} -> Kp={best.kp:.3f} Ki={best.ki:.3f} "
        f"Kd={best.kd:.3f} (IAE {best.iae:.4f})"
    )
else:
    print("\nno design meets the requirements; relax them or widen the grid")
