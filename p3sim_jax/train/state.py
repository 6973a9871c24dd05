"""The train state (a plain pytree, so orbax, optax and jit need nothing special):

    {"step": int32 scalar, "params": pure dict of fp32 arrays, "opt_state": optax state}

`TrainSetup` holds what is fixed for a run: the model's graphdef, the abstract parameters
with their logical names, the optimizer, the mesh and the state's shardings.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import nnx
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from p3sim_jax import parallel
from p3sim_jax.model import Psi, PsiConfig
from p3sim_jax.train import optimizer as optimizer_lib


@dataclasses.dataclass
class TrainSetup:
  model_cfg: PsiConfig
  graphdef: Any
  abstract_params: Any  # nnx.State with logical_axes metadata (ShapeDtypeStructs)
  optimizer: optax.GradientTransformation
  mesh: Mesh
  rules: tuple
  state_specs: Any
  state_shardings: Any

  def abstract_state(self):
    """ShapeDtypeStructs with shardings: the restore target and the AOT-compile input."""
    shapes = jax.eval_shape(self._init_fn, jax.random.key(0))
    return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), shapes, self.state_shardings)

  def _init_fn(self, key):
    model = Psi(self.model_cfg, rngs=nnx.Rngs(params=key))
    params = nnx.to_pure_dict(nnx.state(model, nnx.Param))
    return {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": self.optimizer.init(params)}

  @functools.cached_property
  def _jitted_init(self):
    return jax.jit(self._init_fn, out_shardings=self.state_shardings)

  def init_state(self, seed: int):
    """Initialise directly into the sharded layout (no host copy of the full model). Jitted
    once per setup, so a second run on the same setup (loop.py reuses it) does not retrace."""
    return self._jitted_init(jax.random.key(seed))


def build(config, mesh: Mesh, rules=None) -> TrainSetup:
  """rules: logical-axis rules (default: the config's, config.mesh.logical_axis_rules)."""
  rules = parallel.rules_from_config(config) if rules is None else rules
  model_cfg = PsiConfig.from_config(config.model)
  parallel.check_model(model_cfg, mesh)
  abs_model = nnx.eval_shape(lambda: Psi(model_cfg, rngs=nnx.Rngs(0)))
  graphdef, abstract_params = nnx.split(abs_model)
  opt = optimizer_lib.make_optimizer(config.optimizer, config.schedule, abstract_params)
  p_specs = parallel.param_specs(abstract_params, mesh, rules)
  parallel.check_divisible(nnx.to_pure_dict(abstract_params), p_specs, mesh)
  abs_pure = nnx.to_pure_dict(abstract_params)
  abs_opt = jax.eval_shape(opt.init, abs_pure)
  opt_specs = parallel.optimizer_specs(opt, abs_opt, p_specs)
  specs = {"step": P(), "params": p_specs, "opt_state": opt_specs}
  shardings = parallel.to_shardings(specs, mesh)
  return TrainSetup(model_cfg, graphdef, abstract_params, opt, mesh, tuple(rules), specs, shardings)
