"""The MFU denominator: peak dense bf16 FLOP/s of one device, from a table of chips.

    peak_flops_per_device(device_kind, chip="auto", override=0.0)

`device_kind` is what JAX reports (`jax.devices()[0].device_kind`: "TPU v5 lite",
"NVIDIA H100 80GB HBM3", "cpu", ...), so the trainer and experiments.plan (an abstract TPU
topology) look the peak up from the devices the program is built for. Figures are the
vendors' dense (no sparsity) bf16 peaks per JAX device (a TPU chip, a GPU).

A CPU has no published figure: the "cpu" entry is measured in place, once per process, as
bf16 x bf16 -> fp32 matmuls (the dtype pair the model's matmuls use) on all the host's
simulated devices at once, since they share its cores. It is the share of the machine the
run had at that moment: on a busy host it is low, and MFU high. `experiments.bench.train_step`
measures the peak more carefully; `override` (config train.peak_flops_per_device) sets it.
"""

from __future__ import annotations

import functools
import logging
import time

# (name, patterns in the lower-cased device_kind, peak dense bf16 FLOP/s per device). Searched
# in order: more specific patterns first ("v5 lite" before "v5", "h200" before "h100").
CHIPS: tuple[tuple[str, tuple[str, ...], float | None], ...] = (
  ("tpu_v4", ("tpu v4",), 275e12),
  ("tpu_v5e", ("tpu v5 lite", "tpu v5e"), 197e12),
  ("tpu_v5p", ("tpu v5p", "tpu v5"), 459e12),
  ("tpu_v6e", ("tpu v6 lite", "tpu v6e"), 918e12),
  ("h200", ("h200",), 989e12),
  ("h100_pcie", ("h100 pcie",), 756e12),
  ("h100", ("h100",), 989e12),  # SXM
  ("a100", ("a100",), 312e12),
  ("cpu", ("cpu",), None),  # measured: host_matmul_peak()
)
NAMES = tuple(name for name, _, _ in CHIPS)


def chip_name(device_kind: str) -> str | None:
  """The table's name for a JAX device_kind, or None when the table does not list it."""
  kind = device_kind.lower()
  for name, patterns, _ in CHIPS:
    if any(p in kind for p in patterns):
      return name
  return None


@functools.cache
def host_matmul_peak(local_devices: int = 1, size: int = 2048, repeats: int = 3) -> float:
  """FLOP/s per device of bf16 x bf16 -> fp32 matmuls run on `local_devices` CPU devices at
  once (the host's cores are shared by its simulated devices, as in a training step); the
  best of `repeats` rounds."""
  import jax
  import jax.numpy as jnp

  devices = jax.devices("cpu")[: max(int(local_devices), 1)]
  matmul = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=jnp.float32))
  inputs = [jax.device_put(jnp.ones((size, size), jnp.bfloat16), d) for d in devices]
  for a in inputs:  # compile and warm up on every device
    matmul(a, a).block_until_ready()
  best = float("inf")
  for _ in range(repeats):
    t = time.perf_counter()
    for out in [matmul(a, a) for a in inputs]:  # dispatched together, so they run concurrently
      out.block_until_ready()
    best = min(best, time.perf_counter() - t)
  return 2.0 * size**3 / best  # (devices x 2 size^3 FLOPs) / wall / devices


def peak_flops_per_device(device_kind: str, chip: str = "auto", override: float = 0.0, local_devices: int = 1) -> float:
  """Peak bf16 FLOP/s of one device; 0.0 means "unknown" (the caller logs no MFU).

  chip: "auto" (look device_kind up), a name from NAMES, or "none" (MFU off).
  override: > 0 is used as is (an unlisted chip, a CPU figure measured elsewhere).
  local_devices: devices sharing this host's CPU (a measured CPU peak is split over them)."""
  if override and float(override) > 0:
    return float(override)
  if chip == "none":
    return 0.0
  if chip == "auto":
    name = chip_name(device_kind)
    if name is None:
      return 0.0
  elif chip in NAMES:
    name = chip
  else:
    raise ValueError(f"train.chip={chip!r} is not in the chip table; use 'auto', 'none' or one of {list(NAMES)}")
  peak = dict((n, p) for n, _, p in CHIPS)[name]
  if peak is None:  # the CPU: measured here
    peak = host_matmul_peak(max(int(local_devices), 1))
    logging.info("MFU denominator: %.3g FLOP/s per CPU device, measured (%d devices)", peak, local_devices)
  return peak
