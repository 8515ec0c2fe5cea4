"""Run one experiment alone: python experiments/table1.py [--out DIR] [--quick].

The code is `sostiae_jax.experiments.table1`, so that `sostiae-jax reproduce` runs the same
after a plain `pip install`.
"""

from sostiae_jax.experiments import main

main("table1")
