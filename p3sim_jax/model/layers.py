"""Building blocks: parameter creation with logical names, mixed-precision projections,
RMSNorm and the MLP.

Precision: parameters are stored in param_dtype (fp32) and cast to the compute dtype (bf16)
at use; every matmul accumulates and returns fp32 (`preferred_element_type`), which is how
TPUs work and, on CPU, ~4x faster than a bf16-out matmul. The fp32 result is cast back to
bf16 right away so no fp32 activation copies are stored. Projections go through
kernels.dense, whose CPU backward keeps all three dots on the fast bf16 path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx
from jax.ad_checkpoint import checkpoint_name

from p3sim_jax.kernels.matmul import dense
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.parallel.logical import constrain

LAYERS = "layers"


def param(
  rngs: nnx.Rngs | None,
  shape: Sequence[int],
  names: Sequence[str],
  std: float,
  dtype,
  stack: int | None = None,
  init: str = "normal",
) -> nnx.Param:
  """A Param of `shape` (prefixed by `stack` layers when given) with logical names."""
  if stack is not None:
    shape, names = (stack, *shape), (LAYERS, *names)
  shape = tuple(int(s) for s in shape)
  if init in ("ones", "zeros"):
    value = (jnp.ones if init == "ones" else jnp.zeros)(shape, dtype)
  else:
    value = std * jax.random.truncated_normal(rngs.params(), -2.0, 2.0, shape, jnp.float32)
    value = value.astype(dtype)
  return nnx.Param(value, logical_axes=tuple(names))


def project(x: jax.Array, w: jax.Array, spec: str, dtype, name: str | None = None) -> jax.Array:
  """einsum `spec` in the compute dtype with fp32 accumulation, result in the compute dtype.

  `spec` contracts x's trailing axes with w's leading ones ("bld,dhk->blhk"), which is what
  kernels.dense computes (with a fast backward on CPU); the spec says which axes those are."""
  lhs, out = spec.replace(" ", "").split("->")
  xs, ws = lhs.split(",")
  contract = sum(1 for a in xs if a in ws and a not in out)
  if not contract or xs[len(xs) - contract :] != ws[:contract] or out != xs[: len(xs) - contract] + ws[contract:]:
    raise ValueError(f"project: {spec!r} is not x's trailing axes contracted with w's leading ones")
  y = dense(x, w, contract, dtype)
  return checkpoint_name(y, name) if name else y


class RMSNorm(nnx.Module):
  def __init__(self, dim: int, cfg: PsiConfig, stack: int | None = None):
    self.scale = param(None, (dim,), ("norm",), 1.0, cfg.pdtype, stack, init="ones")
    self.eps = cfg.norm_eps
    self.dtype = cfg.dtype

  def __call__(self, x: jax.Array) -> jax.Array:
    xf = x.astype(jnp.float32)
    inv = jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + self.eps)
    return (xf * inv * self.scale[...].astype(jnp.float32)).astype(self.dtype)


@jax.custom_vjp
def swiglu(h: jax.Array) -> jax.Array:
  """silu(gate) * up for h (..., 2, F) = (gate, up) in the compute dtype; fp32 inside.

  The custom VJP saves only h and recomputes the sigmoid in the backward pass; autodiff
  would keep fp32 sigmoid and silu activations (2 x 4 bytes per hidden unit against h's 2)
  and read them back, and the MLP's elementwise passes are bound by memory on CPU."""
  gate, up = h[..., 0, :].astype(jnp.float32), h[..., 1, :].astype(jnp.float32)
  return (jax.nn.silu(gate) * up).astype(h.dtype)


def _swiglu_fwd(h):
  return swiglu(h), h


def _swiglu_bwd(h, dy):
  gate, up = h[..., 0, :].astype(jnp.float32), h[..., 1, :].astype(jnp.float32)
  dy = dy.astype(jnp.float32)
  sig = jax.nn.sigmoid(gate)
  silu = gate * sig
  d_gate = dy * up * sig * (1.0 + gate * (1.0 - sig))
  return (jnp.stack([d_gate, dy * silu], axis=-2).astype(h.dtype),)


swiglu.defvjp(_swiglu_fwd, _swiglu_bwd)


class MLP(nnx.Module):
  """SwiGLU (gate and up fused into one (embed, 2, mlp) weight) or GELU."""

  def __init__(self, cfg: PsiConfig, rngs: nnx.Rngs, stack: int | None = None):
    d, f = cfg.d_model, cfg.mlp_dim
    self.gated = cfg.mlp_type == "swiglu"
    self.dtype = cfg.dtype
    if self.gated:
      self.wi = param(rngs, (d, 2, f), ("embed", "mlp_gate", "mlp"), 1 / math.sqrt(d), cfg.pdtype, stack)
    else:
      self.wi = param(rngs, (d, f), ("embed", "mlp"), 1 / math.sqrt(d), cfg.pdtype, stack)
    out_std = 1 / math.sqrt(f) / math.sqrt(2 * cfg.num_layers)
    self.wo = param(rngs, (f, d), ("mlp", "embed"), out_std, cfg.pdtype, stack)

  def __call__(self, x: jax.Array) -> jax.Array:
    if self.gated:
      h = project(x, self.wi[...], "bld,dgf->blgf", self.dtype, "mlp_in")
      h = constrain(h, ("batch", "length", None, "act_mlp"))
      h = swiglu(h)
    else:
      h = project(x, self.wi[...], "bld,df->blf", self.dtype, "mlp_in")
      h = jax.nn.gelu(h.astype(jnp.float32)).astype(self.dtype)
    h = constrain(h, ("batch", "length", "act_mlp"))
    return project(h, self.wo[...], "blf,fd->bld", self.dtype, "mlp_out")
