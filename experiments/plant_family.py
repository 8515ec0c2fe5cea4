"""Run one experiment alone: python experiments/plant_family.py [--out DIR] [--quick].

The code is `sostiae_jax.experiments.plant_family`, so that `sostiae-jax reproduce` runs the same
after a plain `pip install`.
"""

from sostiae_jax.experiments import main

main("plant_family")
