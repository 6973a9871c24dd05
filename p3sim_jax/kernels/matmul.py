"""Mixed-precision projections whose backward pass stays on the CPU's fast matmul path.

    y = x @ w       x (..., K) compute dtype, w (K, N) fp32 parameter, fp32 accumulation

On XLA:CPU (YNNPACK, AMX tiles on this machine) a bf16 x bf16 -> fp32 dot runs at
250-600 GFLOP/s only in canonical form: lhs (M, K) row-major contracting its last axis,
rhs (K, N) contracting its first. Autodiff's backward dots are g @ w^T and x^T @ g; XLA
folds each transpose into the dot's dimension numbers, finds that bf16 form unsupported,
and upcasts both operands to fp32 (100-140 GFLOP/s). The backward here materialises the two
transposes in forms the transpose folder leaves alone (the weight as two half-transposes
joined, the activation through a reshape), so all three dots of a projection are canonical
bf16. Measured on this machine, (8192, 512) @ (512, 1536), backward pass: 125 GFLOP/s with
autodiff, 446 GFLOP/s with this VJP (transposes included).

The custom VJP is a CPU device-level optimisation only: on TPU and GPU the MXU/tensor cores
take transposed operands for free, so `dense` is a plain einsum there and the program (and
the v5e plan) is unchanged. Both paths compute the same maths; tests compare them. The
platform comes from kernels.backend.platform().
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from p3sim_jax.kernels import backend


def _weight_transpose(w: jax.Array) -> jax.Array:
  """(K, N) -> (N, K), written so XLA keeps it a copy rather than folding it into the dot."""
  k = w.shape[0]
  if k % 2:
    return w.T
  return jnp.concatenate([w[: k // 2].T, w[k // 2 :].T], axis=1)


def materialized_transpose(x: jax.Array) -> jax.Array:
  """(..., M, K) -> (..., K, M) through a reshape (same reason as above); batched, so
  blockwise attention's backward uses it too."""
  *lead, m, k = x.shape
  if m % 2:
    return jnp.swapaxes(x, -1, -2)
  x = x.reshape(*lead, m // 2, 2, k)
  return jnp.moveaxis(x, -1, -3).reshape(*lead, k, m)


def _dot(a, b):
  return jnp.dot(a, b, preferred_element_type=jnp.float32)


@jax.custom_vjp
def _canonical_matmul(x2: jax.Array, w2: jax.Array) -> jax.Array:
  """x2 (M, K) compute dtype @ w2 (K, N) fp32 -> (M, N) fp32, bf16 operands."""
  return _dot(x2, w2.astype(x2.dtype))


def _canonical_fwd(x2, w2):
  return _canonical_matmul(x2, w2), (x2, w2)


def _canonical_bwd(res, g):
  x2, w2 = res
  g = g.astype(x2.dtype)
  dx = _dot(g, _weight_transpose(w2.astype(x2.dtype))).astype(x2.dtype)
  k, n = w2.shape
  if n < k:
    # Transpose the narrower of the two (M, .) activations: dw^T = g^T x is (N, K), and
    # turning that weight-sized result around costs far less than transposing x.
    dw = _weight_transpose(_dot(materialized_transpose(g), x2))
  else:
    dw = _dot(materialized_transpose(x2), g)
  return dx, dw.astype(w2.dtype)


_canonical_matmul.defvjp(_canonical_fwd, _canonical_bwd)


def dense(x: jax.Array, w: jax.Array, contract: int, dtype, out_dtype=None) -> jax.Array:
  """Contract the last `contract` axes of x with the first `contract` axes of w.

  x (*batch, *k) and w (*k, *n) -> (*batch, *n) in `out_dtype` (default `dtype`), computed
  in `dtype` with fp32 accumulation. On CPU through the canonical-matmul VJP above;
  elsewhere a plain einsum."""
  out_dtype = out_dtype or dtype
  k_shape, n_shape = w.shape[:contract], w.shape[contract:]
  if tuple(x.shape[x.ndim - contract :]) != tuple(k_shape):
    raise ValueError(f"dense: x {x.shape} does not end in w's contracted axes {k_shape}")
  batch = x.shape[: x.ndim - contract]
  if backend.platform() != "cpu":
    y = jnp.tensordot(x.astype(dtype), w.astype(dtype), axes=contract, preferred_element_type=jnp.float32)
    return y.astype(out_dtype)
  x2 = x.astype(dtype).reshape(math.prod(batch), math.prod(k_shape))
  y = _canonical_matmul(x2, w.reshape(math.prod(k_shape), math.prod(n_shape)))
  return y.astype(out_dtype).reshape(*batch, *n_shape)
