"""matmul.dense: the CPU canonical-matmul VJP computes the same projection and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3sim_jax.kernels.matmul import dense
from p3sim_jax.model.layers import project


def _inputs(x_shape, w_shape, y_shape, seed=0):
  k = jax.random.split(jax.random.key(seed), 3)
  x = jax.random.normal(k[0], x_shape, jnp.float32).astype(jnp.bfloat16)
  w = jax.random.normal(k[1], w_shape, jnp.float32)
  cot = jax.random.normal(k[2], y_shape, jnp.float32).astype(jnp.bfloat16)
  return x, w, cot


@pytest.mark.parametrize(
  "spec,x_shape,w_shape,y_shape",
  [
    ("bld,dhk->blhk", (2, 6, 16), (16, 3, 8), (2, 6, 3, 8)),
    ("blhk,hkd->bld", (2, 6, 3, 8), (3, 8, 16), (2, 6, 16)),
    ("blf,fd->bld", (3, 5, 12), (12, 7), (3, 5, 7)),  # odd sizes: plain-transpose path
  ],
)
def test_dense_forward_and_gradients_match_float64(spec, x_shape, w_shape, y_shape):
  x, w, cot = _inputs(x_shape, w_shape, y_shape)
  y, vjp = jax.vjp(lambda x, w: project(x, w, spec, jnp.bfloat16), x, w)
  dx, dw = vjp(cot)
  assert y.dtype == jnp.bfloat16 and dx.dtype == jnp.bfloat16 and dw.dtype == jnp.float32

  xf = np.asarray(x, np.float64)
  wf = np.asarray(w.astype(jnp.bfloat16), np.float64)  # the operand is cast to bf16
  cf = np.asarray(cot, np.float64)
  y_ref = np.einsum(spec, xf, wf)
  lhs, out = spec.split("->")
  xs, ws = lhs.split(",")
  dx_ref = np.einsum(f"{out},{ws}->{xs}", cf, wf)
  dw_ref = np.einsum(f"{xs},{out}->{ws}", xf, cf)
  # y and dx are rounded once to bf16 (rel. 2^-8); dw is fp32 from exact bf16 products.
  np.testing.assert_allclose(np.asarray(y, np.float64), y_ref, rtol=1e-2, atol=1e-2)
  np.testing.assert_allclose(np.asarray(dx, np.float64), dx_ref, rtol=1e-2, atol=1e-2)
  np.testing.assert_allclose(np.asarray(dw, np.float64), dw_ref, rtol=1e-5, atol=1e-4)


def test_dense_matches_plain_einsum_under_jit_and_grad():
  x, w, cot = _inputs((4, 8, 32), (32, 2, 16), (4, 8, 2, 16), seed=1)
  c = cot.astype(jnp.float32)

  def loss(proj):
    return lambda x, w: (proj(x, w).astype(jnp.float32) * c).sum()

  ours = jax.jit(jax.grad(loss(lambda x, w: dense(x, w, 1, jnp.bfloat16)), (0, 1)))(x, w)
  plain = jax.grad(
    loss(
      lambda x, w: jnp.einsum("bld,dgf->blgf", x, w.astype(jnp.bfloat16), preferred_element_type=jnp.float32).astype(
        jnp.bfloat16
      )
    ),
    (0, 1),
  )(x, w)
  np.testing.assert_array_equal(np.asarray(ours[0]), np.asarray(plain[0]))
  np.testing.assert_allclose(np.asarray(ours[1]), np.asarray(plain[1]), rtol=2e-2, atol=0.1)


def test_dense_rejects_mismatched_axes():
  with pytest.raises(ValueError, match="contracted axes"):
    dense(jnp.ones((2, 3, 5), jnp.bfloat16), jnp.ones((4, 6)), 1, jnp.bfloat16)
