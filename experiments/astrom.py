"""Run one experiment alone: python experiments/astrom.py [--out DIR] [--quick].

The code is `sostiae_jax.experiments.astrom`, so that `sostiae-jax reproduce` runs the same
after a plain `pip install`.
"""

from sostiae_jax.experiments import main

main("astrom")
