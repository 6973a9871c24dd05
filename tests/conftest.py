"""Test-wide set-up: CPU backend with 8 simulated devices.

XLA reads XLA_FLAGS when the backend starts, so this must run before anything
imports jax; pytest imports conftest.py first.
"""

import os

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
