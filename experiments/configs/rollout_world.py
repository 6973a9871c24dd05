"""Rollouts and the "p3sim" evaluation predictor for a world_cpu run (docs/results.md §3 "A Psi that learns
the world"): the rollout config with world_cpu's model block and the recipe's codecs.

    python -m experiments.rollout --config experiments/configs/rollout_world.py:s --workdir runs/world/psi_s
    python -m experiments.evaluate --benchmark synthetic --predictor p3sim \
        --config.p3sim_workdir=runs/world/psi_s --config.p3sim_config=experiments/configs/rollout_world.py:s
"""

from experiments.configs import rollout, world_cpu


def get_config(size: str = "s"):
  c = rollout.get_config()
  c.pretrain = world_cpu.get_config(size)
  c.workdir = f"runs/world/psi_{size or 's'}"
  c.codecs.update(
    dict(rgb="runs/world/hlq_rgb/codec", depth="runs/world/hlq_depth/codec", flow="runs/world/hlq_flow/codec")
  )
  c.clip.frames = 8
  c.simulator.update(world_cpu.BEST_SIMULATOR)
  return c
