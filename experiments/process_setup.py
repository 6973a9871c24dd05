"""Process set-up for the entry points: the one place that changes the process itself.

Every entry point (`python -m experiments.NAME`) ends with `cli.run(main, ...)`, and cli.run
calls `configure` below after parsing the flags and before calling `main`, so importing an
entry point changes nothing about the process (tests/test_process_setup.py checks pretrain,
rollout and plan). Two imports still set a variable: geometry/gl.py picks PyOpenGL's platform
(read when OpenGL is first imported), and experiments/bench/train_step.py pins JAX to the
CPU. What `configure` does, in order:

1. Host runtime (experiments/cpu_runtime.py), on CPU hosts only and unless
   P3SIM_CPU_RUNTIME=0: glibc malloc settings, which glibc reads only at process start, so
   the interpreter is re-executed once with them (same argv, so the flags are parsed again),
   and XLA:CPU's 512-bit vectors on AVX-512 hosts.
2. Simulated CPU devices: with cpu_devices=N > 0 (experiments.pretrain's --cpu_devices,
   default 8) XLA's host platform is given N devices, so the sharded program of a pod runs on
   one CPU. An XLA_FLAGS that already sets the count wins.
3. Compiling for a TPU that is not there (experiments.plan, tpu_compile_only=True): the
   environment libtpu reads (TPU_COMPILE_ONLY_ENV), unless the user set it, so that it
   does not look for TPU hosts.

All three work through environment variables read once, when JAX's backend starts (XLA,
libtpu), so `configure` must run before anything touches a device; it raises if something
already did.
"""

from __future__ import annotations

import os

from experiments import cpu_runtime

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
TPU_COMPILE_ONLY_ENV = {
  "TPU_WORKER_HOSTNAMES": "localhost",  # quiets libtpu's host lookup
  "TPU_ACCELERATOR_TYPE": "v5litepod-256",
}


def _backend_started() -> bool:
  import sys

  if "jax" not in sys.modules:
    return False
  from jax._src import xla_bridge

  return xla_bridge.backends_are_initialized()


def simulate_cpu_devices(n: int) -> None:
  """Give XLA's host platform n devices (n <= 0, or a count already in XLA_FLAGS: no change)."""
  xla_flags = os.environ.get("XLA_FLAGS", "")
  if int(n) <= 0 or DEVICE_COUNT_FLAG in xla_flags:
    return
  os.environ["XLA_FLAGS"] = f"{xla_flags} {DEVICE_COUNT_FLAG}={int(n)}".strip()


def configure(*, cpu_devices: int | None = None, tpu_compile_only: bool = False) -> None:
  """Apply the process set-up above; may replace the process (os.execve) to do so."""
  if _backend_started():
    raise RuntimeError(
      "process set-up must run before JAX's backend starts (it reads XLA_FLAGS once); "
      "something touched a device first (at import time?)"
    )
  cpu_runtime.configure()
  if cpu_devices is not None:
    simulate_cpu_devices(cpu_devices)
  if tpu_compile_only:
    for k, v in TPU_COMPILE_ONLY_ENV.items():
      os.environ.setdefault(k, v)
