"""Checks that arrays, a batch and a model's sizes shard evenly on a mesh; errors name what does not."""

from __future__ import annotations

import math

import jax
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from p3sim_jax.parallel.errors import ShardingConfigError
from p3sim_jax.parallel.mesh import batch_shards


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
  shards = batch_shards(mesh)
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
