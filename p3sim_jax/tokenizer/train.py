"""HLQ training pieces: optimizer, data-parallel train step, evaluation, batch sampling.

Functional NNX: the model is split once into (graphdef, params); the jitted step merges
them, so params and optimizer state are plain pytrees that orbax saves directly.
Data parallelism: a 1-D mesh over all devices, axis "data"; the batch is sharded on its
leading axis, parameters and optimizer state are replicated, XLA inserts the gradient
all-reduce.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.hlq import HLQ
from p3sim_jax.tokenizer.losses import LossConfig, abs_rel, end_point_error, hlq_loss, psnr
from p3sim_jax.tokenizer.modality import from_model, to_model


def data_mesh(devices=None) -> Mesh:
  devices = np.asarray(devices if devices is not None else jax.devices())
  return Mesh(devices.reshape(-1), ("data",))


def make_optimizer(b1: float = 0.9, b2: float = 0.99, clip: float = 1.0):
  """Clipped Adam without a learning rate: the step scales by the lr it is given (the host
  computes it from the step: `learning_rate(step / total_steps, step, ...)`)."""
  return optax.chain(optax.clip_by_global_norm(clip), optax.scale_by_adam(b1=b1, b2=b2))


def learning_rate(progress: float, step: int, peak: float, warmup: int, final_fraction: float = 0.05) -> float:
  """Linear warmup over `warmup` steps, then cosine from peak to final_fraction * peak
  as progress = step / total_steps goes 0 -> 1. A function of the step alone (never of wall
  time), so a run's codec does not depend on the machine's load."""
  warm = min(1.0, (step + 1) / max(1, warmup))
  p = min(max(progress, 0.0), 1.0)
  cos = final_fraction + (1 - final_fraction) * 0.5 * (1 + np.cos(np.pi * p))
  return float(peak * warm * cos)


def init_model(cfg: HLQConfig, seed: int):
  """-> (graphdef, params): the HLQ split into its static graph and its parameters.

  Initialised inside one jit (eager init runs hundreds of tiny ops, slow on a busy CPU)."""
  graphdef, _ = nnx.split(nnx.eval_shape(lambda: HLQ(cfg, rngs=nnx.Rngs(0))))
  return graphdef, _jitted_init(cfg)(jax.random.key(seed))


@functools.lru_cache(maxsize=16)
def _jitted_init(cfg: HLQConfig):
  return jax.jit(lambda key: nnx.state(HLQ(cfg, rngs=nnx.Rngs(key))))


def make_train_step(
  cfg: HLQConfig,
  loss_cfg: LossConfig,
  graphdef,
  tx,
  mesh: Mesh,
  distance_fn: Callable | None = None,
  weight_decay: float = 0.0,
):
  """-> step(params, opt_state, batch, perceptual_params, lr) -> (params, opt_state, metrics).

  batch = {"x": (B, H, W, C) user units, "mask": (B, H, W, 1) float}; B % devices == 0.
  """
  replicated = NamedSharding(mesh, P())
  sharded = NamedSharding(mesh, P("data"))

  def loss_fn(params, batch, perceptual_params):
    model = nnx.merge(graphdef, params)
    x_model = to_model(cfg, batch["x"])
    out = model(x_model)
    perceptual = (perceptual_params, distance_fn) if distance_fn is not None else None
    return hlq_loss(cfg, loss_cfg, out, x_model, batch["mask"], perceptual)

  def step(params, opt_state, batch, perceptual_params, lr):
    (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, perceptual_params)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * (u + weight_decay * p), params, updates)
    terms["grad_norm"] = optax.global_norm(grads)
    # NaN guard (checked by the caller, one step behind): this step's loss and gradient, and
    # the parameters it produced.
    terms["finite"] = (
      jnp.isfinite(terms["loss/total"]) & jnp.isfinite(terms["grad_norm"]) & jnp.isfinite(optax.global_norm(params))
    )
    return params, opt_state, terms

  return jax.jit(
    step,
    in_shardings=(replicated, replicated, sharded, replicated, replicated),
    out_shardings=(replicated, replicated, replicated),
    donate_argnums=(0, 1),
  )


class NonFiniteError(FloatingPointError):
  """A codec train step produced a NaN or infinite loss, gradient norm or parameter norm."""


def check_finite(step: int, terms: dict, last_saved: int | None) -> None:
  """Raise NonFiniteError naming the step unless terms["finite"] (fetches one scalar)."""
  if bool(terms["finite"]):
    return
  values = ", ".join(f"{k}={float(terms[k]):.4g}" for k in ("loss/total", "grad_norm") if k in terms)
  raise NonFiniteError(
    f"codec step {step} is not finite ({values}); stopped without saving this state. "
    + (f"The newest checkpoint is step {last_saved}." if last_saved else "No checkpoint was saved.")
  )


def make_eval_fn(cfg: HLQConfig, graphdef):
  """-> fn(params, x, mask) -> per-image metrics and reconstructions, via integer codes."""

  def evaluate(params, x, mask):
    model = nnx.merge(graphdef, params)
    idx = model.encode_indexes(to_model(cfg, x))
    rec = from_model(cfg, model.decode_indexes(idx))
    coarse = from_model(cfg, model.coarse_from_indexes(idx, x.shape[1:3]))
    idx_again = model.encode_indexes(to_model(cfg, rec))
    out = {
      "recon": rec,
      "coarse": coarse,
      "codes": idx,
      "code_stable": jnp.mean((idx_again == idx).astype(jnp.float32), axis=(1, 2, 3)),
      "patch_stable": jnp.mean(jnp.all(idx_again == idx, -1).astype(jnp.float32), (1, 2)),
    }
    if cfg.modality == "rgb":
      out["psnr"], out["coarse_psnr"] = psnr(rec, x), psnr(coarse, x)
    elif cfg.modality == "depth":
      out["abs_rel"], out["coarse_abs_rel"] = abs_rel(rec, x), abs_rel(coarse, x)
      disp = lambda z: cfg.disparity_scale / jnp.where(z > 0, z, jnp.inf)
      out["disparity_psnr"] = psnr(jnp.clip(disp(rec), 0, 1), jnp.clip(disp(x), 0, 1))
    else:
      out["epe"], out["coarse_epe"] = end_point_error(rec, x, mask), end_point_error(coarse, x, mask)
    return out

  return jax.jit(evaluate)


SCALARS = (
  "psnr",
  "coarse_psnr",
  "abs_rel",
  "coarse_abs_rel",
  "disparity_psnr",
  "epe",
  "coarse_epe",
  "code_stable",
  "patch_stable",
)


def evaluate_split(eval_fn, params, x: np.ndarray, mask: np.ndarray, batch_size: int):
  """Means over a whole split of every per-image scalar metric; plus the first batch's images."""
  sums, n, first = {}, 0, None
  for i in range(0, len(x), batch_size):
    out = eval_fn(params, jnp.asarray(x[i : i + batch_size]), jnp.asarray(mask[i : i + batch_size]))
    if first is None:
      first = {k: np.asarray(out[k]) for k in ("recon", "coarse")}
    for k in SCALARS:
      if k in out:
        sums[k] = sums.get(k, 0.0) + float(jnp.sum(out[k]))
    n += out["code_stable"].shape[0]
  return {k: v / n for k, v in sums.items()}, first


class FrameSampler:
  """Random training batches from in-memory frames, with random horizontal flips."""

  def __init__(self, modality: str, x: np.ndarray, mask: np.ndarray, seed: int, flip: bool = True, crop: int = 0):
    if len(x) == 0:
      raise ValueError("no training frames")
    if crop and (crop > min(x.shape[1:3])):
      raise ValueError(f"crop {crop} is larger than the frames {x.shape[1:3]}")
    self.modality, self.x, self.mask, self.flip, self.crop = modality, x, mask, flip, crop
    self.rng = np.random.default_rng(seed)

  def get_state(self) -> dict:
    return self.rng.bit_generator.state

  def set_state(self, state: dict) -> None:
    self.rng.bit_generator.state = state

  state, restore = get_state, set_state  # older names

  def sample(self, batch_size: int) -> dict[str, np.ndarray]:
    idx = self.rng.integers(0, len(self.x), batch_size)
    if self.crop:  # random crops (any offset): cheaper steps, more varied patch contents
      c, (h, w) = self.crop, self.x.shape[1:3]
      i0, j0 = self.rng.integers(0, h - c + 1, batch_size), self.rng.integers(0, w - c + 1, batch_size)
      x = np.stack([self.x[k, i : i + c, j : j + c] for k, i, j in zip(idx, i0, j0)])
      mask = np.stack([self.mask[k, i : i + c, j : j + c] for k, i, j in zip(idx, i0, j0)])
    else:
      x, mask = self.x[idx].copy(), self.mask[idx].copy()
    if self.flip:
      flip = self.rng.random(batch_size) < 0.5
      x[flip], mask[flip] = x[flip][:, :, ::-1], mask[flip][:, :, ::-1]
      if self.modality == "flow":
        x[flip, ..., 0] *= -1.0  # mirrored columns: dx changes sign
    return {"x": x, "mask": mask}


class MixedSource:
  """Training batches drawn from several sources by weight (data.mix): per batch, the row
  counts are multinomial(batch_size, weights) from a seeded generator, the rows of each source
  come in the order of `sources`. Each source has sample(n), get_state(), set_state(state);
  the state is the generator's and every source's, so a resumed run draws the same batches."""

  def __init__(self, sources: dict, weights: dict[str, float], seed: int):
    if set(sources) != set(weights) or not sources:
      raise ValueError(f"mixture weights {weights} do not name the sources {sorted(sources)}")
    total = float(sum(weights.values()))
    if total <= 0 or any(w < 0 for w in weights.values()):
      raise ValueError(f"mixture weights must be >= 0 and not all 0, got {weights}")
    self.names = list(sources)
    self.sources, self.p = sources, np.asarray([weights[n] / total for n in self.names])
    self.rng = np.random.default_rng([seed, 0x313])

  def sample(self, batch_size: int) -> dict[str, np.ndarray]:
    counts = self.rng.multinomial(batch_size, self.p)
    parts = [self.sources[n].sample(int(k)) for n, k in zip(self.names, counts) if k]
    return {key: np.concatenate([b[key] for b in parts]) for key in ("x", "mask")}

  def get_state(self) -> dict:
    return {"rng": self.rng.bit_generator.state, "sources": {n: s.get_state() for n, s in self.sources.items()}}

  def set_state(self, state: dict) -> None:
    self.rng.bit_generator.state = state["rng"]
    for n, s in self.sources.items():
      s.set_state(state["sources"][n])


def parse_mix(spec: str) -> dict[str, float]:
  """'images=0.8,clips=0.2' -> {'images': 0.8, 'clips': 0.2}."""
  out = {}
  for part in filter(None, (p.strip() for p in spec.split(","))):
    name, _, w = part.partition("=")
    try:
      out[name.strip()] = float(w) if w else 1.0
    except ValueError:
      raise ValueError(f"data.mix {spec!r}: weight {w!r} of {name!r} is not a number") from None
  return out
