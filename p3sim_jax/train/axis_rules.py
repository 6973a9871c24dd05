"""The default logical-axis rules and mesh axes, as plain data.

Kept apart from sharding.py (which imports JAX) so that configs can name them without
importing JAX: experiments/configs/base.py sets mesh.logical_axis_rules from RULES while an
entry point is still parsing its flags, before its process set-up (experiments/process_setup.py).
"""

from __future__ import annotations

from typing import Any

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
