"""AdamW with global-norm clipping and the WSD schedule; no weight decay on norm scales
and biases (logical name "norm")."""

from __future__ import annotations

import jax
import optax
from flax import nnx

from p3sim_jax.train import schedule as schedule_lib


def decay_mask(abstract_state):
  """Pure dict of bools: decay every parameter except RMSNorm scales and biases."""
  axes = jax.tree.map(
    lambda v: v.get_metadata().get("logical_axes"), abstract_state, is_leaf=lambda x: isinstance(x, nnx.Variable)
  )
  return jax.tree.map(lambda n: "norm" not in n, nnx.to_pure_dict(axes), is_leaf=lambda x: isinstance(x, tuple))


def make_optimizer(opt_cfg, sched_cfg, abstract_state) -> optax.GradientTransformation:
  lr = schedule_lib.from_config(sched_cfg)
  return optax.chain(
    optax.clip_by_global_norm(opt_cfg.grad_clip) if opt_cfg.grad_clip > 0 else optax.identity(),
    optax.adamw(
      lr,
      b1=opt_cfg.b1,
      b2=opt_cfg.b2,
      eps=opt_cfg.eps,
      weight_decay=opt_cfg.weight_decay,
      mask=decay_mask(abstract_state),
    ),
  )
