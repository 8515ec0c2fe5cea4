"""The differentiable research path: a custom objective in JAX, and gradients through the loop.

python examples/custom_objective.py

1. Tune three PIDF loops for the ISE to the target plus a control-effort term, written as a JAX
   function of one case's arrays, ``fn(t, y, u, y_target)``, and compare the peak control
   signal with the default IAE tuning.
2. For a small family ``k exp(-L s)/(T s + 1)^2``, tune each member (default search), then take
   ``jax.grad`` of its loop's IAE to the target with respect to the plant's parameters, dead time
   included, at the tuned gains. At an interior optimum the gains' own gradient is zero, so this
   is also how fast the *optimal* IAE changes with each parameter (the envelope theorem).
"""

import jax
import jax.numpy as jnp

import sostiae_jax as sj
from sostiae_jax.differentiable import expression_criterion

EFFORT = 0.02  # weight of the control effort against the ISE


def ise_and_effort(t, y, u, y_target):
    """ISE to the target plus EFFORT x the integral of (u - u_final)^2."""
    tracking = jnp.trapezoid((y_target - y) ** 2, t)
    effort = jnp.trapezoid((u - u[-1]) ** 2, t)
    return tracking + EFFORT * effort


plants = ["1/(s+1)^2", "1/(s+1)^3", "1/((s+1)*(0.5*s+1)*(0.2*s+1))"]
custom = sj.tune_batch(plants, ts=4.0, po=2.0, structure="PIDF", tf=0.1, objective=ise_and_effort)
plain = sj.tune_batch(plants, ts=4.0, po=2.0, structure="PIDF", tf=0.1)
print(f"PIDF (Tf = 0.1 s), Ts = 4 s, PO = 2 %: ISE + {EFFORT} effort vs the default IAE")
for name, ours, reference in zip(plants, custom, plain, strict=True):
    value = float(ise_and_effort(ours.t, ours.y, ours.u, ours.y_target))
    print(
        f"  {name:32s} Kp={ours.kp:6.3f} Ki={ours.ki:6.3f} Kd={ours.kd:6.3f}  fn={value:.5f}  "
        f"peak |u| {ours.peak_control:6.2f} (IAE tuning {reference.peak_control:6.2f})  "
        f"{ours.status.label}"
    )

expression = sj.parse_expression("k*exp(-L*s)/(T*s+1)^2", ["k", "T", "L"])
members = [
    {"k": 1.0, "T": 1.0, "L": 0.2},
    {"k": 2.0, "T": 1.0, "L": 0.4},
    {"k": 1.0, "T": 2.0, "L": 0.3},
]
tuned = sj.tune_batch(
    [expression.evaluate(v)[:2] for v in members],
    ts=6.0,
    po=2.0,
    structure="PIDF",
    tf=0.1,
    delays=[v["L"] for v in members],
)
print("\nSensitivity of the tuned loop's IAE to the target (PIDF, Ts = 6 s, PO = 2 %)")
print("  member              IAE      dIAE/dk   dIAE/dT   dIAE/dL")


t, target = tuned[0].t, tuned[0].y_target  # the members share their reporting grid (0.01 s)


@jax.jit
def iae_and_gradient(values, gains):
    def iae(v):
        return expression_criterion(
            expression, v, gains, t, target, structure="PIDF", tf=0.1, max_delay=0.5
        )

    return jax.value_and_grad(iae)(values)


for values, result in zip(members, tuned, strict=True):
    value, grad = iae_and_gradient(values, jnp.array([result.kp, result.ki, result.kd]))
    label = ", ".join(f"{k}={v:g}" for k, v in values.items())
    print(
        f"  {label:18s} {float(value):.5f}  {float(grad['k']):+8.4f}  {float(grad['T']):+8.4f}"
        f"  {float(grad['L']):+8.4f}   (tuner: {result.objective:.5f})"
    )
