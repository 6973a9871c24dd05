"""The backend picker: which platform ("cpu", "gpu", "tpu") the program is being built for.

Every backend-specific choice in p3sim_jax (which attention kernel "auto" means, whether a
projection takes the CPU matmul VJP, the KV cache's dtype, whether the sampler stores bf16
weights) asks `platform()` and nothing else.

The platform comes from the mesh the program is built on: the `mesh` argument, else the mesh
of the active logical-axis rules (p3sim_jax.parallel.logical.axis_rules, which the train step,
the ahead-of-time plan and the sampler enter). That mesh may hold a TPU topology's abstract
devices while the host is a CPU (experiments.plan compiles for v5e-256 on a CPU machine), so
the platform must not be read from the process. With no mesh at all (a model called on its
own, single-device tests) it falls back to `jax.default_backend()`, the platform jit places
arrays on by default.
"""

from __future__ import annotations

import jax
from jax.sharding import Mesh

from p3sim_jax.parallel import logical


def platform(mesh: Mesh | None = None) -> str:
  """ "cpu", "gpu" or "tpu": `mesh`'s devices, else the active rules' mesh, else jax's default backend."""
  if mesh is None:
    ctx = logical.active()
    mesh = None if ctx is None else ctx[0]
  if mesh is not None:
    return mesh.devices.flat[0].platform
  return jax.default_backend()
