"""Blockwise causal attention (flash-style custom VJP): same function and gradients as
causal softmax attention, to the accuracy of the bf16 XLA path it replaces on CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3sim_jax.kernels.blockwise_attention import blockwise_causal_attention

B, L, H, D = 2, 32, 3, 8


def _inputs(seed=0):
  ks = jax.random.split(jax.random.key(seed), 4)
  q, k, v = (jax.random.normal(kk, (B, L, H, D), jnp.float32).astype(jnp.bfloat16) for kk in ks[:3])
  return q, k, v, jax.random.normal(ks[3], (B, L, H, D), jnp.float32)


def _xla(q, k, v):
  return jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation="xla")


def _grads(fn, q, k, v, g):
  return jax.grad(lambda q, k, v: (fn(q, k, v).astype(jnp.float32) * g).sum(), (0, 1, 2))(q, k, v)


@pytest.mark.parametrize("chunk", [8, 16])
def test_matches_float32_attention_as_closely_as_the_bf16_xla_path(chunk):
  q, k, v, g = _inputs()
  ours = lambda q, k, v: blockwise_causal_attention(q, k, v, chunk)
  f32 = [a.astype(jnp.float32) for a in (q, k, v)]
  exact_out = _xla(*f32)
  exact_grads = _grads(_xla, *f32, g)
  err = lambda a, b: float(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32)).max())
  assert err(ours(q, k, v), exact_out) <= 1.5 * err(_xla(q, k, v), exact_out) + 1e-3
  for mine, xla, exact in zip(_grads(ours, q, k, v, g), _grads(_xla, q, k, v, g), exact_grads):
    assert mine.dtype == jnp.bfloat16
    assert err(mine, exact) <= 1.5 * err(xla, exact) + 1e-2


def test_is_causal_a_later_key_or_value_never_changes_an_earlier_output():
  q, k, v, _ = _inputs(seed=1)
  out = blockwise_causal_attention(q, k, v, 8)
  k2 = k.at[:, 20:].set(0.0)
  v2 = v.at[:, 20:].add(5.0)
  out2 = blockwise_causal_attention(q, k2, v2, 8)
  np.testing.assert_array_equal(np.asarray(out[:, :20]), np.asarray(out2[:, :20]))
  assert not np.array_equal(np.asarray(out[:, 20:]), np.asarray(out2[:, 20:]))
