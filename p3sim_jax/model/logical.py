"""Logical axis names for activations, mapped to the mesh by rules set by the trainer.

Model code names what an array's axes *are* ("batch", "length", "embed", ...) and calls
`constrain(x, names)`. With no rules active (single device, the sampler, tests) that is a
no-op; inside `axis_rules(mesh, rules)` it becomes `with_sharding_constraint` with the
PartitionSpec the rules give. Parameters carry their logical names as `logical_axes`
metadata on the nnx.Param; p3sim_jax.train.sharding turns those into shardings.

Rules are (logical name, mesh axes) pairs, where mesh axes is None (replicated), one mesh
axis name or a tuple of them. A config gives them as a mapping (config.mesh.
logical_axis_rules); `normalize_rules` checks either form and returns the pairs.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Sequence

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

Rules = Sequence[tuple[str, str | tuple[str, ...] | None]]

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


def normalize_rules(rules, mesh_axes: Sequence[str] | None = None, known: Sequence[str] | None = None) -> tuple:
  """Rules as a tuple of (name, target) pairs, from pairs or a mapping (a ConfigDict too).

  A target must be None, a mesh axis name or a sequence of them; with mesh_axes, names outside
  it are errors, and with `known` (the logical names the model uses) so are unknown logical
  names (a typo would otherwise replicate silently)."""
  items = list(rules.items()) if hasattr(rules, "items") else [tuple(r) for r in rules]
  out, problems = [], []
  for item in items:
    if len(item) != 2 or not isinstance(item[0], str):
      problems.append(f"{item!r} is not a (logical name, mesh axes) pair")
      continue
    name, target = item
    if target is not None and not isinstance(target, str):
      target = tuple(target)
      if not all(isinstance(a, str) for a in target):
        problems.append(f"{name}: mesh axes {target!r} must be names")
        continue
    axes = () if target is None else ((target,) if isinstance(target, str) else target)
    bad = [a for a in axes if mesh_axes is not None and a not in mesh_axes]
    if bad:
      problems.append(f"{name}: {bad} not mesh axes {tuple(mesh_axes)}")
    if known is not None and name not in known:
      problems.append(f"{name!r} is not a logical axis name (known: {sorted(known)})")
    out.append((name, target))
  if problems:
    raise ValueError("invalid logical-axis rules: " + "; ".join(problems))
  return tuple(out)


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
