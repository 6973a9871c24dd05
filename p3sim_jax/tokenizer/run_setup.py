"""A tokenizer run's fixed pieces from its config (experiments/configs/hlq_*.py): the HLQConfig,
the LossConfig, the perceptual network, the checks that fail before anything runs, and the
sharded TokenizerSetup. experiments.train_tokenizer trains with them; experiments.plan compiles
the same step ahead of time."""

from __future__ import annotations

import functools

import numpy as np

from p3sim_jax import parallel
from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.losses import LossConfig
from p3sim_jax.tokenizer.perceptual import load_feature_network, parse_perceptual
from p3sim_jax.tokenizer.train import build_setup, check_batch
from p3sim_jax.train.checkpoint import check_keep


def hlq_config(config) -> HLQConfig:
  return HLQConfig.from_dict(
    {k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in config.model.to_dict().items()}
  )


def loss_config(config) -> LossConfig:
  """LossConfig from config.loss; loss.perceptual ('dinov2:DIR', 'lpips', 'lpips_alexnet:PATH')
  names the perceptual network and its checkpoint (it overrides perceptual_network and
  perceptual_checkpoint; "" keeps them: LPIPS AlexNet by default)."""
  d = config.loss.to_dict()
  spec = d.pop("perceptual", "")
  if spec:
    if not d.get("perceptual_weight", 0.0) > 0:
      raise ValueError(f"loss.perceptual={spec!r} is set but loss.perceptual_weight is {d.get('perceptual_weight')}")
    d["perceptual_network"], d["perceptual_checkpoint"] = parse_perceptual(spec)
  return LossConfig(**d)


def perceptual_network(config):
  """(params, distance_fn) of the loss's perceptual network, or (None, None) without one."""
  loss_cfg = loss_config(config)
  if loss_cfg.perceptual_weight <= 0:
    return None, None
  return _feature_network(loss_cfg.perceptual_network, loss_cfg.perceptual_checkpoint)


@functools.lru_cache(maxsize=4)
def _feature_network(name: str, checkpoint: str):
  # one load per process: the same distance function keeps build_setup's cache (and the
  # compiled step) for a second run of the config
  return load_feature_network(name, checkpoint)


def check_run_settings(config) -> None:
  """Settings that would do nothing, divide by zero or lose checkpoints fail before anything runs."""
  t = config.train
  for key in ("steps", "batch_size", "log_every", "eval_every", "eval_batch_size"):
    v = t[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
      raise ValueError(f"train.{key} must be a positive integer, got {v!r}")
  if not np.isfinite(float(t.lr)) or t.lr <= 0:
    raise ValueError(f"train.lr must be a positive finite number, got {t.lr!r}")
  check_keep(config.checkpoint.keep)


def make_setup(config, mesh, distance_fn=None):
  """The TokenizerSetup of `config` on `mesh` (parallel.make_mesh(config.mesh)): the
  model, loss and optimizer, sharded by config.mesh's logical-axis rules. Raises
  ShardingConfigError for a config that cannot shard (a batch that does not split over
  data x fsdp, a tensor axis, weights that do not divide)."""
  t = config.train
  check_batch(t.batch_size, mesh)
  return build_setup(
    hlq_config(config),
    loss_config(config),
    mesh,
    rules=parallel.rules_from_config(config),
    grad_clip=t.grad_clip,
    weight_decay=t.weight_decay,
    distance_fn=distance_fn,
    fsdp_min_size=int(config.mesh.get("fsdp_min_size", 0)),
  )
