"""Per-device memory of a compiled XLA program (experiments.plan, experiments.plan_serving)."""

from __future__ import annotations

FIELDS = (("argument", "arguments"), ("output", "outputs"), ("alias", "aliased"), ("temp", "temporaries"))


def per_device_bytes(compiled) -> dict:
  """Bytes per device of `compiled` (a jax Compiled): arguments, outputs, aliased (outputs that
  reuse an argument's buffer, so counted once), temporaries, code, and their total, the peak
  the program needs resident: arguments + outputs - aliased + temporaries + code."""
  mem = compiled.memory_analysis()
  b = {k: int(getattr(mem, f"{k}_size_in_bytes", 0) or 0) for k, _ in FIELDS + (("generated_code", "code"),)}
  out = {name: b[k] for k, name in FIELDS}
  out["code"] = b["generated_code"]
  out["total"] = b["argument"] + b["output"] - b["alias"] + b["temp"] + b["generated_code"]
  return out
