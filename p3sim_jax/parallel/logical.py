"""Logical axis names for activations, mapped to the mesh by the active rules.

Model code names what an array's axes *are* ("batch", "length", "embed", ...) and calls
`constrain(x, names)`. With no rules active (single device, the sampler, tests) that is a
no-op; inside `axis_rules(mesh, rules)` it becomes `with_sharding_constraint` with the
PartitionSpec the rules give. Parameters carry their logical names as `logical_axes`
metadata on the nnx.Param; p3sim_jax.parallel.specs turns those into shardings. The rules
themselves, and their checks, are rules.py's.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Sequence

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from p3sim_jax.parallel.rules import Rules

_ACTIVE: contextvars.ContextVar[tuple[Mesh, dict] | None] = contextvars.ContextVar("p3sim_axis_rules", default=None)


def logical_to_spec(names: Sequence[str | None], rules: dict, mesh: Mesh | None = None) -> PartitionSpec:
  """PartitionSpec for logical `names`; a mesh axis is used at most once (first come first
  served) and mesh axes of size 1 are dropped so specs stay readable."""
  used: set[str] = set()
  out = []
  for name in names:
    target = rules.get(name) if name is not None else None
    if target is None:
      out.append(None)
      continue
    axes = (target,) if isinstance(target, str) else tuple(target)
    axes = tuple(a for a in axes if a not in used and (mesh is None or mesh.shape[a] > 1))
    used.update(axes)
    out.append(axes[0] if len(axes) == 1 else (axes or None))
  return PartitionSpec(*out)


@contextlib.contextmanager
def axis_rules(mesh: Mesh, rules: Rules):
  token = _ACTIVE.set((mesh, dict(rules)))
  try:
    yield
  finally:
    _ACTIVE.reset(token)


def active() -> tuple[Mesh, dict] | None:
  return _ACTIVE.get()


def constrain(x: jax.Array, names: Sequence[str | None]) -> jax.Array:
  ctx = _ACTIVE.get()
  if ctx is None:
    return x
  mesh, rules = ctx
  if len(names) != x.ndim:
    raise ValueError(f"logical names {tuple(names)} do not match array of shape {x.shape}")
  return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, logical_to_spec(names, rules, mesh)))
