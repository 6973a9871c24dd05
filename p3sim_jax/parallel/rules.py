"""The mesh axes, the default logical-axis rules, and the checks of a config's own rules.

Rules are (logical name, mesh axes) pairs, where mesh axes is None (replicated), one mesh
axis name or a tuple of them. With the defaults, every weight matrix is split over "fsdp"
along its embed dimension (ZeRO-3 / FSDP: XLA all-gathers a layer's weights for its matmuls
and reduce-scatters its gradients), heads / mlp / vocab go over "tensor", and the batch goes
over ("data", "fsdp"). A config sets its own rules in config.mesh.logical_axis_rules
(experiments/configs/base.py), as pairs or a mapping; `rules_from_config` reads them.

Plain data and no JAX, so that configs can name them without importing JAX:
experiments/configs/base.py sets mesh.logical_axis_rules from RULES while an entry point is
still parsing its flags, before its process set-up (experiments/process_setup.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from p3sim_jax.parallel.errors import ShardingConfigError

Rules = Sequence[tuple[str, str | tuple[str, ...] | None]]

MESH_AXES = ("data", "fsdp", "tensor")

RULES: tuple[tuple[str, Any], ...] = (
  # activations
  ("batch", ("data", "fsdp")),
  ("length", None),
  ("act_embed", None),
  ("act_heads", "tensor"),
  ("act_kv_heads", "tensor"),
  ("act_mlp", "tensor"),
  ("act_vocab", "tensor"),
  # parameters
  ("embed", "fsdp"),
  ("vocab", "tensor"),
  ("heads", "tensor"),
  ("kv_heads", "tensor"),
  ("mlp", "tensor"),
  ("mlp_gate", None),
  ("head_dim", None),
  ("layers", None),
  ("norm", None),
)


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


def rules_from_config(config) -> tuple:
  """config.mesh.logical_axis_rules as checked (name, mesh axes) pairs; RULES when absent."""
  rules = config.mesh.get("logical_axis_rules", None) if "mesh" in config else None
  if rules is None:
    return RULES
  try:
    return normalize_rules(rules, MESH_AXES, known=[name for name, _ in RULES])
  except ValueError as e:
    raise ShardingConfigError(f"config.mesh.logical_axis_rules: {e}") from None
