"""Run one experiment alone: python experiments/design_grid.py [--out DIR] [--quick].

The code is `sostiae_jax.experiments.design_grid`, so that `sostiae-jax reproduce` runs the same
after a plain `pip install`.
"""

from sostiae_jax.experiments import main

main("design_grid")
