"""Pretraining Psi: state and sharding, the train step, the loop, checkpoints, metrics.

Submodules are imported on use (`from p3sim_jax.train.loop import train`); this file makes
the directory a regular package, so `find_packages` (setup.py) ships it in the wheel.
"""
