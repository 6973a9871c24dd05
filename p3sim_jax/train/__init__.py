"""Pretraining Psi: state, the train step, the loop, checkpoints, metrics (the sharding is p3sim_jax.parallel's).

Submodules are imported on use (`from p3sim_jax.train.loop import train`); this file makes
the directory a regular package, so `find_packages` (setup.py) ships it in the wheel.
"""
