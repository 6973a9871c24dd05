"""How arrays split over devices: the mesh, the logical axis names and their rules, the
shardings of parameters and batches, and the checks that sizes shard evenly.

- errors.py   ShardingConfigError.
- rules.py    MESH_AXES, the default RULES, normalize_rules, rules_from_config (no JAX).
- logical.py  logical_to_spec, axis_rules (the active rules), active, constrain.
- mesh.py     mesh_shape, make_mesh, batch_shards (data x fsdp).
- specs.py    param_specs, width_param_specs, optimizer_specs, to_shardings, batch_sharding.
- checks.py   check_divisible, check_batch, check_model.

Imports nothing else of p3sim_jax. The names below load their module on first use, so that
a config reading parallel.rules (plain data) does not import JAX (tests/test_faults.py).
"""

from __future__ import annotations

import importlib

_MODULE_OF = {
  "ShardingConfigError": "errors",
  "MESH_AXES": "rules",
  "RULES": "rules",
  "Rules": "rules",
  "normalize_rules": "rules",
  "rules_from_config": "rules",
  "logical_to_spec": "logical",
  "axis_rules": "logical",
  "active": "logical",
  "constrain": "logical",
  "mesh_shape": "mesh",
  "make_mesh": "mesh",
  "batch_shards": "mesh",
  "param_specs": "specs",
  "width_param_specs": "specs",
  "optimizer_specs": "specs",
  "to_shardings": "specs",
  "batch_sharding": "specs",
  "check_divisible": "checks",
  "check_batch": "checks",
  "check_model": "checks",
}

__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
  module = _MODULE_OF.get(name)
  if module is None:
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
  return getattr(importlib.import_module(f"{__name__}.{module}"), name)


def __dir__():
  return sorted(set(globals()) | set(_MODULE_OF))
