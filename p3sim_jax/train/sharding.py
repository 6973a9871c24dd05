"""Device mesh, logical-axis rules and the checks that a config can shard.

Mesh axes are ("data", "fsdp", "tensor"). Parameters carry logical axis names (their
`logical_axes` metadata); RULES map logical names to mesh axes. With the defaults, every
weight matrix is split over "fsdp" along its embed dimension (ZeRO-3 / FSDP: XLA all-gathers
a layer's weights for its matmuls and reduce-scatters its gradients), heads / mlp / vocab go
over "tensor", and the batch goes over ("data", "fsdp"). A config sets its own rules in
config.mesh.logical_axis_rules (experiments/configs/base.py); `rules_from_config` reads them.

Models whose parameters carry no logical names (the HLQ tokenizer's convolutions) get them
from their shapes (`width_param_specs`): each weight's widest channel dimension that divides
evenly is named "embed", so the same rules shard it over "fsdp" (FSDP) when the mesh has an
fsdp axis, and replicate it (data parallel) when it does not.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
import optax
from flax import nnx
from jax.experimental import mesh_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from p3sim_jax.model.logical import logical_to_spec, normalize_rules
from p3sim_jax.train.axis_rules import MESH_AXES, RULES  # noqa: F401  (re-exported)


class ShardingConfigError(ValueError):
  pass


def rules_from_config(config) -> tuple:
  """config.mesh.logical_axis_rules as checked (name, mesh axes) pairs; RULES when absent."""
  rules = config.mesh.get("logical_axis_rules", None) if "mesh" in config else None
  if rules is None:
    return RULES
  try:
    return normalize_rules(rules, MESH_AXES, known=[name for name, _ in RULES])
  except ValueError as e:
    raise ShardingConfigError(f"config.mesh.logical_axis_rules: {e}") from None


def mesh_shape(mesh_cfg, num_devices: int) -> tuple[int, int, int]:
  """(data, fsdp, tensor) with one -1 filled in from the device count."""
  shape = [int(mesh_cfg[a]) for a in MESH_AXES]
  if shape.count(-1) > 1:
    raise ShardingConfigError(f"at most one mesh axis may be -1, got {dict(zip(MESH_AXES, shape))}")
  if -1 in shape:
    rest = math.prod(s for s in shape if s != -1)
    if num_devices % rest:
      raise ShardingConfigError(f"mesh {dict(zip(MESH_AXES, shape))}: {num_devices} devices not divisible by {rest}")
    shape[shape.index(-1)] = num_devices // rest
  if math.prod(shape) != num_devices:
    raise ShardingConfigError(
      f"mesh {dict(zip(MESH_AXES, shape))} has {math.prod(shape)} slots but there are "
      f"{num_devices} devices (data * fsdp * tensor must equal the device count)"
    )
  return tuple(shape)


def make_mesh(mesh_cfg, devices: Sequence[jax.Device] | None = None) -> Mesh:
  devices = list(jax.devices() if devices is None else devices)
  shape = mesh_shape(mesh_cfg, len(devices))
  try:
    grid = mesh_utils.create_device_mesh(shape, devices=devices)
  except Exception:  # CPU / unusual topologies: plain order is fine
    grid = np.asarray(devices).reshape(shape)
  return Mesh(grid, MESH_AXES)


def _logical_axes(abstract_state) -> Any:
  return jax.tree.map(
    lambda v: v.get_metadata().get("logical_axes"), abstract_state, is_leaf=lambda x: isinstance(x, nnx.Variable)
  )


def param_specs(abstract_state, mesh: Mesh, rules=RULES):
  """Pure dict of PartitionSpecs matching nnx.to_pure_dict(params)."""
  rules = dict(rules)
  names = nnx.to_pure_dict(_logical_axes(abstract_state))
  return jax.tree.map(lambda n: logical_to_spec(n, rules, mesh), names, is_leaf=lambda x: isinstance(x, tuple))


def width_param_specs(shapes, mesh: Mesh, rules=RULES, *, min_size: int = 0, name: str = "embed"):
  """PartitionSpecs (a tree like `shapes`) for parameters without logical names.

  A weight's candidate dimensions are its last two (a conv kernel's input and output
  channels, a dense kernel's input and output features, a bias's only one): the widest of
  them that divides by the mesh axes `name` maps to under `rules` is named `name` (the
  output side on a tie), the rest stay replicated. Weights of fewer than `min_size` elements
  are replicated whole: sharding them saves a few bytes per device and costs a collective
  each step."""
  rules = dict(rules)
  target = rules.get(name)
  axes = () if target is None else ((target,) if isinstance(target, str) else tuple(target))
  shards = math.prod(mesh.shape[a] for a in axes)

  def spec(s):
    shape = tuple(s.shape)
    if shards <= 1 or math.prod(shape) < max(int(min_size), 1):
      return P()
    candidates = [d for d in range(max(len(shape) - 2, 0), len(shape)) if shape[d] % shards == 0]
    if not candidates:
      return P()
    chosen = max(candidates, key=lambda d: (shape[d], d))
    return logical_to_spec([name if d == chosen else None for d in range(len(shape))], rules, mesh)

  return jax.tree.map(spec, shapes)


def optimizer_specs(optimizer, abstract_opt_state, param_specs):
  """The optimizer state's PartitionSpecs: each per-parameter array (Adam's moments) as its
  parameter, everything else (step counts) replicated."""

  return optax.tree_map_params(
    optimizer,
    lambda _, s: s,
    abstract_opt_state,
    param_specs,
    transform_non_params=lambda _: P(),
    is_leaf=lambda x: isinstance(x, P),
  )


def to_shardings(specs, mesh: Mesh):
  return jax.tree.map(lambda s: NamedSharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, P))


def check_divisible(shapes, specs, mesh: Mesh, what: str = "parameter") -> None:
  """Every sharded dimension must divide by its mesh axes' product; errors name the array."""
  flat_shapes = jax.tree_util.tree_flatten_with_path(shapes)[0]
  flat_specs = jax.tree.leaves(specs, is_leaf=lambda x: isinstance(x, P))
  problems = []
  for (path, shp), spec in zip(flat_shapes, flat_specs):
    for dim, axes in zip(shp.shape, tuple(spec)):
      if axes is None:
        continue
      n = math.prod(mesh.shape[a] for a in ((axes,) if isinstance(axes, str) else axes))
      if dim % n:
        problems.append(f"{jax.tree_util.keystr(path)} dim {dim} over {axes} ({n} devices)")
  if problems:
    raise ShardingConfigError(f"{what}s do not shard evenly: " + "; ".join(problems[:8]))


def check_batch(global_batch: int, microbatches: int, mesh: Mesh, unit: str = "sequences") -> None:
  """The global batch must split into microbatches that each split over (data, fsdp)."""
  shards = mesh.shape["data"] * mesh.shape["fsdp"]
  if microbatches < 1 or global_batch % microbatches:
    raise ShardingConfigError(f"global batch {global_batch} is not divisible by microbatches={microbatches}")
  micro = global_batch // microbatches
  if micro % shards:
    raise ShardingConfigError(
      f"microbatch of {micro} {unit} (global batch {global_batch} / {microbatches} "
      f"microbatches) is not divisible by data*fsdp = {mesh.shape['data']}*"
      f"{mesh.shape['fsdp']} = {shards} batch shards"
    )


def check_model(model_cfg, mesh: Mesh) -> None:
  t = mesh.shape["tensor"]
  for name, v in (
    ("num_heads", model_cfg.num_heads),
    ("num_kv_heads", model_cfg.kv_heads),
    ("mlp_dim", model_cfg.mlp_dim),
    ("vocab_size", model_cfg.vocab_size),
  ):
    if v % t:
      raise ShardingConfigError(f"{name}={v} is not divisible by tensor={t}")


def batch_sharding(mesh: Mesh, rules=RULES) -> NamedSharding:
  """Sharding of a (B, L, ...) batch array: B over the batch axes, the rest replicated."""
  return NamedSharding(mesh, logical_to_spec(("batch",), dict(rules), mesh))
