"""Multi-step rollout (experiments/rollout.py) and the "p3sim" evaluation predictor.

    python -m experiments.rollout --config experiments/configs/rollout.py --workdir runs/tiny

`pretrain` is the pretraining run's own config (its `model` block rebuilds Psi, the rest
gives the checkpoint's layout): keep it equal to the run's --config (tiny.py by default;
override e.g. --config.pretrain.model.d_model=... only to match a run that did).
"""

import dataclasses

from ml_collections import ConfigDict

from experiments.configs import tiny


def simulator_config() -> ConfigDict:
  """SimulatorConfig's fields (p3sim_jax/simulator/config.py) as an overridable block."""
  from p3sim_jax.simulator import SimulatorConfig

  d = dataclasses.asdict(SimulatorConfig())
  d["memory"]["bounds"] = ConfigDict({"lo": (0.0, 0.0, 0.0), "hi": (0.0, 0.0, 0.0)})  # all 0: from frame 0
  # A property of the Psi run, not of the rollout: build.build_simulator takes the run's own
  # data.flow_reference from its config.json.
  del d["flow_reference"]
  return ConfigDict(d)


def sampler_mesh() -> ConfigDict:
  """The sampler's (data, fsdp, tensor) mesh over this process's devices (one -1: the rest):
  p3sim_jax.simulator.build.DEFAULT_SAMPLER_MESH, which says why."""
  from p3sim_jax.simulator.build import DEFAULT_SAMPLER_MESH

  return ConfigDict(dict(DEFAULT_SAMPLER_MESH))


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.pretrain = tiny.get_config()
  c.workdir = "runs/tiny"  # pretraining workdir (WORKDIR/checkpoints/STEP)
  c.step = 0  # checkpoint step; 0 = latest
  # Per modality: a codec directory (experiments.train_tokenizer's WORKDIR/codec), "reference"
  # (data_pipeline's training-free codec, what the quickstart's token store used) or "none".
  c.codecs = ConfigDict(dict(rgb="reference", depth="reference", flow="reference"))
  c.simulator = simulator_config()
  # The clip to roll out: an existing clip directory, or a held-out synthetic clip of one
  # benchmark case (nvs: camera moves; object: objects move; joint: both), motions and
  # cameras from its ground truth.
  # count: roll out clips index, index + 1, ... of the case (held-out clips only).
  c.clip = ConfigDict(dict(path="", case="joint", index=0, frames=5, count=1))
  c.rollout = ConfigDict(
    dict(
      steps=4,  # predicted frames (clip frames stride, 2*stride, ...)
      stride=1,
      samples=1,  # samples per step (the first is integrated and continued)
      futures=1,  # independent rollouts of each clip (future f draws from seed + f)
      seed=0,
    )
  )
  # Trajectories (clips x futures) stepped together, one batched simulator step each
  # (Simulator.step_many: one sampler call, rows split over the mesh). The evaluation
  # runner's batch is experiments/configs/evaluate.py's batch_items.
  c.batch_items = 8
  c.sampler_mesh = sampler_mesh()
  c.out = ""  # default: WORKDIR/rollout_<case>_<index>
  # evaluation predictor: sample key = f(seed, item); diagnostics: teacher-forced NLL of each
  # item's truth beside the copy prior (one extra forward pass per item)
  c.predictor = ConfigDict(dict(seed=0, diagnostics=True))
  return c
