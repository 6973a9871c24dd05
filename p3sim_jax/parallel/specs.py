"""PartitionSpecs and shardings of parameters, optimizer state and batches, from logical names.

Parameters carry logical axis names (their `logical_axes` metadata), which the rules
(rules.py) map to mesh axes. Models whose parameters carry no logical names (the HLQ
tokenizer's convolutions) get them from their shapes (`width_param_specs`): each weight's
widest channel dimension that divides evenly is named "embed", so the same rules shard it
over "fsdp" (FSDP) when the mesh has an fsdp axis, and replicate it (data parallel) when it
does not.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from p3sim_jax.parallel.logical import logical_to_spec
from p3sim_jax.parallel.rules import RULES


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


def batch_sharding(mesh: Mesh, rules=RULES) -> NamedSharding:
  """Sharding of a (B, L, ...) batch array: B over the batch axes, the rest replicated."""
  return NamedSharding(mesh, logical_to_spec(("batch",), dict(rules), mesh))
