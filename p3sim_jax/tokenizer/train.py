"""HLQ training pieces: the sharded setup and train step, the optimizer and its schedule,
evaluation, batch sampling.

The tokenizer trains on Psi's stack (p3sim_jax/train/): the ("data", "fsdp", "tensor") mesh of
`parallel.make_mesh(config.mesh)` and its logical-axis rules. The batch is split over
("data", "fsdp") by the "batch" rule. The parameters carry no logical names of their own;
`parallel.width_param_specs` names each weight's widest channel dimension "embed", which the
rules send to "fsdp". So with fsdp = 1 (the default) parameters and optimizer state are
replicated (data parallel: XLA all-reduces the gradients), and with fsdp > 1 they are split
over that axis (FSDP: XLA all-gathers a layer's weights for its convolutions and
reduce-scatters their gradients). The network has no tensor-parallel layers.

Functional NNX: the model is split once into (graphdef, params); the state is a plain pytree
{"params": pure dict, "opt_state": optax state}, which orbax saves directly. The learning
rate is an input of the step, computed on the host from the step number alone.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from p3sim_jax import parallel
from p3sim_jax.tokenizer.codec import abstract_model
from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.hlq import HLQ
from p3sim_jax.tokenizer.losses import LossConfig, abs_rel, end_point_error, hlq_loss, psnr
from p3sim_jax.tokenizer.modality import from_model, to_model

# What the NaN guard's message shows (p3sim_jax.train.finite.check_finite)
FINITE_KEYS = ("loss/total", "grad_norm", "param_norm")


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
  """-> (graphdef, params): the HLQ split into its static graph and its parameters (an
  nnx.State on the default device; the codec benches build a Codec from it).

  Initialised inside one jit (eager init runs hundreds of tiny ops, slow on a busy CPU)."""
  graphdef, _ = nnx.split(abstract_model(cfg))
  return graphdef, _jitted_init(cfg)(jax.random.key(seed))


@functools.lru_cache(maxsize=16)
def _jitted_init(cfg: HLQConfig):
  return jax.jit(lambda key: nnx.state(HLQ(cfg, rngs=nnx.Rngs(key))))


def _init_params(cfg: HLQConfig, key) -> dict:
  """The parameters as a pure dict: the same values as init_model's (one key, one init)."""
  return nnx.to_pure_dict(nnx.state(HLQ(cfg, rngs=nnx.Rngs(key))))


def make_step_fn(
  cfg: HLQConfig,
  loss_cfg: LossConfig,
  graphdef,
  tx,
  distance_fn=None,
  weight_decay: float = 0.0,
  gather: NamedSharding | None = None,
):
  """-> step(state, batch, perceptual_params, lr) -> (state, terms), not jitted.

  state = {"params", "opt_state"}; batch = {"x": (B, H, W, C) user units, "mask": (B, H, W, 1)}.
  terms: the loss terms, grad_norm, param_norm and "finite" (the NaN guard's flag: this
  step's loss and gradient, and the parameters it produced).
  gather: with FSDP, the replicated sharding the forward pass gathers the weights to (its
  transpose reduce-scatters the gradients back to the weights' shards). Without it XLA
  propagates a weight's channel sharding into the activations, which are split over the
  batch, and falls back to replicating them whole ("involuntary full rematerialization")."""

  def loss_fn(params, batch, perceptual_params):
    if gather is not None:
      params = jax.tree.map(lambda p: jax.lax.with_sharding_constraint(p, gather), params)
    model = nnx.merge(graphdef, params)
    x_model = to_model(cfg, batch["x"])
    out = model(x_model)
    perceptual = (perceptual_params, distance_fn) if distance_fn is not None else None
    return hlq_loss(cfg, loss_cfg, out, x_model, batch["mask"], perceptual)

  def step(state, batch, perceptual_params, lr):
    params = state["params"]
    (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, perceptual_params)
    updates, opt_state = tx.update(grads, state["opt_state"], params)
    params = jax.tree.map(lambda p, u: p - lr * (u + weight_decay * p), params, updates)
    terms["grad_norm"] = optax.tree.norm(grads)
    terms["param_norm"] = optax.tree.norm(params)
    terms["finite"] = (
      jnp.isfinite(terms["loss/total"]) & jnp.isfinite(terms["grad_norm"]) & jnp.isfinite(terms["param_norm"])
    )
    return {"params": params, "opt_state": opt_state}, terms

  return step


@dataclasses.dataclass(eq=False)
class TokenizerSetup:
  """What is fixed for a tokenizer run: model, loss, optimizer, mesh, rules and the shardings."""

  cfg: HLQConfig
  loss_cfg: LossConfig
  graphdef: Any
  optimizer: optax.GradientTransformation
  mesh: Mesh
  rules: tuple
  abstract_params: Any  # pure dict of ShapeDtypeStructs
  state_specs: Any  # {"params": PartitionSpecs, "opt_state": PartitionSpecs}
  state_shardings: Any
  batch_sharding: NamedSharding  # (B, H, W, C): B over the "batch" rule's axes
  replicated: NamedSharding
  distance_fn: Callable | None
  weight_decay: float

  @functools.cached_property
  def train_step(self):
    """jit(step) with explicit shardings, the state donated; one per setup (build_setup
    caches setups, so runs of one config in a process share the compiled step)."""
    gather = self.replicated if self.params_sharded else None  # data parallel: nothing to gather
    step = make_step_fn(
      self.cfg, self.loss_cfg, self.graphdef, self.optimizer, self.distance_fn, self.weight_decay, gather
    )
    batch = {"x": self.batch_sharding, "mask": self.batch_sharding}
    return jax.jit(
      step,
      in_shardings=(self.state_shardings, batch, self.replicated, self.replicated),
      out_shardings=(self.state_shardings, self.replicated),
      donate_argnums=(0,),
    )

  @property
  def params_sharded(self) -> bool:
    """Whether any parameter is split over the mesh (FSDP) rather than replicated."""
    return any(len(s) for s in jax.tree.leaves(self.state_specs["params"], is_leaf=lambda x: isinstance(x, P)))

  @functools.cached_property
  def eval_fn(self):
    return make_eval_fn(self.cfg, self.graphdef)

  def _init_fn(self, key):
    params = _init_params(self.cfg, key)
    return {"params": params, "opt_state": self.optimizer.init(params)}

  @functools.cached_property
  def _jitted_init(self):
    return jax.jit(self._init_fn, out_shardings=self.state_shardings)

  def init_state(self, seed: int):
    """The initial state, made directly in its sharded layout."""
    return self._jitted_init(jax.random.key(seed))

  def abstract_state(self):
    """ShapeDtypeStructs with shardings: the restore target and the ahead-of-time input."""
    shapes = jax.eval_shape(self._init_fn, jax.random.key(0))
    return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, self.state_shardings)

  def abstract_batch(self, batch_size: int, height: int, width: int) -> dict:
    c = self.cfg.channels
    return {
      "x": jax.ShapeDtypeStruct((batch_size, height, width, c), jnp.float32, sharding=self.batch_sharding),
      "mask": jax.ShapeDtypeStruct((batch_size, height, width, 1), jnp.float32, sharding=self.batch_sharding),
    }

  def global_batch(self, local: dict) -> dict:
    """This process's rows (host arrays) -> the global batch, sharded over the batch axes."""
    return {k: jax.make_array_from_process_local_data(self.batch_sharding, np.asarray(v)) for k, v in local.items()}

  def put_replicated(self, tree):
    return None if tree is None else jax.device_put(tree, self.replicated)

  def params_state(self, params) -> nnx.State:
    """Pure-dict parameters (device or host) -> the nnx.State a Codec and save_codec take."""
    state = nnx.state(abstract_model(self.cfg))
    nnx.replace_by_pure_dict(state, params)
    return state


def build_setup(
  cfg: HLQConfig,
  loss_cfg: LossConfig,
  mesh: Mesh,
  *,
  rules=parallel.RULES,
  grad_clip: float = 1.0,
  weight_decay: float = 0.0,
  distance_fn: Callable | None = None,
  fsdp_min_size: int = 0,
) -> TokenizerSetup:
  """The setup of one tokenizer run on `mesh` (parallel.make_mesh(config.mesh)).

  Raises ShardingConfigError for a mesh the tokenizer cannot use (a tensor axis) or rules
  that do not shard its parameters evenly. Cached: a second run of the same config in one
  process reuses the compiled step."""
  return _build_setup(
    cfg, loss_cfg, mesh, tuple(rules), float(grad_clip), float(weight_decay), distance_fn, int(fsdp_min_size)
  )


@functools.lru_cache(maxsize=4)
def _build_setup(cfg, loss_cfg, mesh, rules, grad_clip, weight_decay, distance_fn, fsdp_min_size) -> TokenizerSetup:
  if mesh.shape["tensor"] != 1:
    raise parallel.ShardingConfigError(
      f"mesh {dict(mesh.shape)}: the HLQ tokenizer has no tensor-parallel layers; set mesh.tensor=1 "
      f"(mesh.data for data parallelism, mesh.fsdp to shard its parameters)"
    )
  graphdef, abstract = nnx.split(abstract_model(cfg))
  abstract_params = nnx.to_pure_dict(abstract)
  tx = make_optimizer(clip=grad_clip)
  p_specs = parallel.width_param_specs(abstract_params, mesh, rules, min_size=fsdp_min_size)
  parallel.check_divisible(abstract_params, p_specs, mesh)
  opt_specs = parallel.optimizer_specs(tx, jax.eval_shape(tx.init, abstract_params), p_specs)
  specs = {"params": p_specs, "opt_state": opt_specs}
  return TokenizerSetup(
    cfg=cfg,
    loss_cfg=loss_cfg,
    graphdef=graphdef,
    optimizer=tx,
    mesh=mesh,
    rules=rules,
    abstract_params=abstract_params,
    state_specs=specs,
    state_shardings=parallel.to_shardings(specs, mesh),
    batch_sharding=parallel.batch_sharding(mesh, rules),
    replicated=NamedSharding(mesh, P()),
    distance_fn=distance_fn,
    weight_decay=weight_decay,
  )


def check_batch(batch_size: int, mesh: Mesh) -> None:
  """train.batch_size must split over the batch axes (data x fsdp) and over the processes."""
  try:
    parallel.check_batch(int(batch_size), 1, mesh, unit="images")
  except parallel.ShardingConfigError as e:
    raise parallel.ShardingConfigError(f"train.batch_size={batch_size} cannot shard: {e}") from None
  if batch_size % jax.process_count():
    raise parallel.ShardingConfigError(
      f"train.batch_size={batch_size} is not divisible by the {jax.process_count()} processes"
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
