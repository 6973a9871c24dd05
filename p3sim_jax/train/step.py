"""The jitted train step: microbatch gradient accumulation, clipping, AdamW.

Loss normalisation is over the whole global batch (sum of weighted NLL / sum of weights),
so a step with M microbatches computes the same update as one with a single batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from p3sim_jax import parallel
from p3sim_jax.parallel import logical
from p3sim_jax.train import schedule as schedule_lib
from p3sim_jax.train.loss import chunked_cross_entropy, shift_targets
from p3sim_jax.train.state import TrainSetup

BATCH_KEYS = ("tokens", "positions", "modality", "loss_weights")


def _split_microbatches(x, m: int):
  """(B, ...) -> (M, B/M, ...) taking every M-th row, so each microbatch keeps an even share
  of every device's rows (a contiguous split would put a microbatch on a subset of devices)."""
  b = x.shape[0]
  return x.reshape(b // m, m, *x.shape[1:]).swapaxes(0, 1)


def make_loss_fn(setup: TrainSetup, z_loss: float, ce_chunk: int):
  cfg = setup.model_cfg

  def loss_fn(params, mb):
    model = nnx.merge(setup.graphdef, params)
    h, _ = model.hidden(mb["tokens"], mb["positions"], mb["modality"])
    sums = chunked_cross_entropy(
      h, model.head[...], mb["targets"], mb["weights"], mb["types"], cfg.num_token_types, ce_chunk
    )
    return sums["nll"] + z_loss * sums["z"], sums

  return loss_fn


def make_train_step(setup: TrainSetup, train_cfg, sched_cfg):
  """Returns train_step(state, batch) -> (state, metrics), not yet jitted (see jit_train_step)."""
  m = int(train_cfg.microbatches)
  loss_fn = make_loss_fn(setup, float(train_cfg.z_loss), int(train_cfg.ce_chunk))
  grad_fn = jax.grad(loss_fn, has_aux=True)
  lr_fn = schedule_lib.from_config(sched_cfg)
  param_shardings = setup.state_shardings["params"]

  def train_step(state, batch):
    with logical.axis_rules(setup.mesh, setup.rules):
      params = state["params"]
      targets, weights, types = shift_targets(batch)
      data = {
        "tokens": batch["tokens"],
        "positions": batch["positions"],
        "modality": batch["modality"],
        "targets": targets,
        "weights": weights,
        "types": types,
      }
      if m == 1:
        grads, sums = grad_fn(params, data)
      else:
        micro = jax.tree.map(lambda x: _split_microbatches(x, m), data)

        def accumulate(carry, mb):
          mb = jax.tree.map(lambda x: logical.constrain(x, ("batch",) + (None,) * (x.ndim - 1)), mb)
          g, s = grad_fn(params, mb)
          carry = jax.tree.map(jnp.add, carry, (g, s))
          g_acc = jax.lax.with_sharding_constraint(carry[0], param_shardings)
          return (g_acc, carry[1]), None

        zero_g = jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params)
        zero_s = jax.eval_shape(lambda: grad_fn(params, jax.tree.map(lambda x: x[0], micro))[1])
        zero_s = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zero_s)
        (grads, sums), _ = jax.lax.scan(accumulate, (zero_g, zero_s), micro)

      denom = jnp.maximum(sums["weight"], 1.0)
      grads = jax.tree.map(lambda g: g / denom, grads)
      grad_norm = optax.tree.norm(grads)
      updates, opt_state = setup.optimizer.update(grads, state["opt_state"], params)
      new_params = optax.apply_updates(params, updates)
      new_state = {"step": state["step"] + 1, "params": new_params, "opt_state": opt_state}
      loss, param_norm = sums["nll"] / denom, optax.tree.norm(new_params)
      metrics = {
        "loss": loss,
        "z_loss": sums["z"] / denom,
        "grad_norm": grad_norm,
        "param_norm": param_norm,
        # One on-device scalar the loop checks every step (NaN guard): the loss and gradient
        # of this step, and the parameters it produced (a NaN learning rate poisons them while
        # this step's loss is still finite).
        "finite": jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(param_norm),
        "lr": lr_fn(state["step"]),
        "supervised_tokens": sums["weight"],
        "per_type_loss": sums["per_type_nll"] / jnp.maximum(sums["per_type_weight"], 1e-9),
        "per_type_weight": sums["per_type_weight"],
      }
      return new_state, metrics

  return train_step


def batch_shardings(setup: TrainSetup):
  bs = parallel.batch_sharding(setup.mesh, setup.rules)
  return {k: bs for k in BATCH_KEYS}


def jit_train_step(setup: TrainSetup, train_cfg, sched_cfg):
  """jit with explicit in/out shardings and the state donated."""
  step = make_train_step(setup, train_cfg, sched_cfg)
  replicated = NamedSharding(setup.mesh, P())
  return jax.jit(
    step,
    in_shardings=(setup.state_shardings, batch_shardings(setup)),
    out_shardings=(setup.state_shardings, replicated),
    donate_argnums=(0,),
  )


def abstract_batch(setup: TrainSetup, global_batch: int, seq_len: int):
  sh = batch_shardings(setup)
  shapes = {
    "tokens": ((global_batch, seq_len), jnp.int32),
    "positions": ((global_batch, seq_len, 4), jnp.int32),
    "modality": ((global_batch, seq_len), jnp.int32),
    "loss_weights": ((global_batch, seq_len), jnp.float32),
  }
  return {k: jax.ShapeDtypeStruct(s, d, sharding=sh[k]) for k, (s, d) in shapes.items()}
