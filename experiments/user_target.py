"""Run one experiment alone: python experiments/user_target.py [--out DIR] [--quick].

The code is `sostiae_jax.experiments.user_target`, so that `sostiae-jax reproduce` runs the same
after a plain `pip install`.
"""

from sostiae_jax.experiments import main

main("user_target")
