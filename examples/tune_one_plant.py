"""Tune one plant given as a control.TransferFunction, print the figures and plot the response.

python examples/tune_one_plant.py [OUT_DIR]
"""

import sys
from pathlib import Path

import control
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import sostiae_jax as sj  # noqa: E402

out = Path(sys.argv[1] if len(sys.argv) > 1 else "examples-out")
out.mkdir(parents=True, exist_ok=True)

G = control.tf([1], [1, 3, 3, 1])  # 1/(s+1)^3
r = sj.tune(G, ts=2.5, po=1.0, structure="PID")
print(f"Kp={r.kp:.4f} Ki={r.ki:.4f} Kd={r.kd:.4f}  IAE={r.iae:.4f}  objective={r.objective:.5f}")
print(f"settling time {r.settling_time:.2f} s, overshoot {r.overshoot:.2f} %, {r.status.label}")
print("controller:", r.controller())

fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(r.t, r.y_target, "k--", label="target")
ax.plot(r.t, r.y, label="closed loop")
ax.set(xlabel="t (s)", ylabel="y", title="1/(s+1)^3, PID, Ts = 2.5 s, PO = 1 %")
ax.legend()
fig.tight_layout()
fig.savefig(out / "tune_one_plant.png", dpi=100)
print("wrote", out / "tune_one_plant.png")
