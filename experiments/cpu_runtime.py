"""Process settings for entry points whose arrays live in host memory (the CPU backend).

Two settings, both measured on the 2-core AMX host this project is developed on
(experiments/bench/train_step.py, small config):

- glibc malloc. XLA:CPU takes each executable's temporaries from malloc. glibc serves
  blocks above 32 MiB with mmap and unmaps them on free, so every step faults its working
  set back in, 4 KiB at a time (in a VM each fault is a hypervisor exit). Keeping freed
  memory in the heap (no mmap, no trimming) and backing it with transparent huge pages
  made one forward block of blockwise attention 3.5x faster (16.6 -> 4.7 ms) and the
  attention forward+backward 1.4x faster. glibc reads GLIBC_TUNABLES once, at process
  start, so `configure` re-executes the program with them set.
- XLA:CPU emits 256-bit vector code by default, even on AVX-512 machines (a guard against
  the frequency drop of early AVX-512 parts). Preferring 512-bit vectors made the small
  config's step ~10% faster here. XLA reads XLA_FLAGS when the backend starts, which is
  after `configure` runs.

Neither changes the maths (wider vectors may reorder an fp32 reduction's partial sums, so
the last bits can differ from a run without the flag; runs with it are reproducible). Both
are skipped on TPU/GPU hosts and when P3SIM_CPU_RUNTIME=0; a setting the user already gave
is left alone.
"""

from __future__ import annotations

import glob
import os
import sys

TUNABLES = ("glibc.malloc.hugetlb=1", "glibc.malloc.mmap_max=0", "glibc.malloc.trim_threshold=1099511627776")
VECTOR_FLAG = "--xla_cpu_prefer_vector_width"
_REEXECUTED = "P3SIM_CPU_RUNTIME_APPLIED"


def runs_on_host() -> bool:
  """True when JAX will run on the CPU: JAX_PLATFORMS says cpu, or no accelerator device
  nodes exist (TPU VMs have /dev/accel* or /dev/vfio/<n>, GPU hosts /dev/nvidia<n>)."""
  platforms = os.environ.get("JAX_PLATFORMS", "").strip().lower()
  if platforms:
    return platforms.split(",")[0] == "cpu"
  patterns = ("/dev/accel*", "/dev/vfio/[0-9]*", "/dev/nvidia[0-9]*", "/dev/kfd")
  return not any(glob.glob(p) for p in patterns)


def _has_avx512() -> bool:
  try:
    with open("/proc/cpuinfo") as f:
      return " avx512f" in f.read(1 << 16)
  except OSError:
    return False


def configure() -> None:
  """Apply the settings above; may replace the process (os.execve) to do so."""
  if os.environ.get("P3SIM_CPU_RUNTIME", "1") == "0" or not runs_on_host():
    return
  xla_flags = os.environ.get("XLA_FLAGS", "")
  if VECTOR_FLAG not in xla_flags and _has_avx512():
    os.environ["XLA_FLAGS"] = f"{xla_flags} {VECTOR_FLAG}=512".strip()
  current = os.environ.get("GLIBC_TUNABLES", "")
  if os.environ.get(_REEXECUTED) or "glibc.malloc" in current or not sys.platform.startswith("linux"):
    return
  env = dict(os.environ, GLIBC_TUNABLES=":".join(([current] if current else []) + list(TUNABLES)))
  env[_REEXECUTED] = "1"
  sys.stdout.flush()
  sys.stderr.flush()
  os.execve(sys.executable, sys.orig_argv, env)


def force_host_devices(count: int) -> None:
  """Make the CPU backend expose `count` devices (XLA's forced host platform device count), so
  a mesh can split rows over the host's cores. XLA reads XLA_FLAGS when the backend starts:
  call this before the first JAX computation. count <= 0 leaves the setting alone."""
  if count <= 0:
    return
  flag = "--xla_force_host_platform_device_count"
  kept = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(flag)]
  os.environ["XLA_FLAGS"] = " ".join([*kept, f"{flag}={int(count)}"])
