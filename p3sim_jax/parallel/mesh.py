"""The device mesh, axes ("data", "fsdp", "tensor"), and how many ways it splits a batch."""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh

from p3sim_jax.parallel.errors import ShardingConfigError
from p3sim_jax.parallel.rules import MESH_AXES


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


def batch_shards(mesh: Mesh) -> int:
  """The pieces a batch splits into on `mesh`: data x fsdp (the default rules' "batch" axes;
  "tensor" holds every row whole)."""
  return mesh.shape["data"] * mesh.shape["fsdp"]
