"""The query, key and value projections of one attention layer: x @ Wq, x @ Wk, x @ Wv.

On CPU the three weights are joined into one (embed, H + 2 KV, head_dim) matrix and x is
projected once: one wide dot is faster there than three narrow ones, and its backward pass
is one dot for dx instead of three plus two adds. Elsewhere (TPU, GPU) the three projections
stay separate, so the program the v5e plan compiles is the plain one. The parameters are
three arrays on every backend (checkpoints and shardings do not depend on it), and each
result carries its own remat name ("q_proj", "k_proj", "v_proj") either way, so a remat
policy names the same tensors on every backend.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from p3sim_jax.kernels import backend
from p3sim_jax.kernels.matmul import dense

NAMES = ("q_proj", "k_proj", "v_proj")


def qkv_projection(x: jax.Array, wq: jax.Array, wk: jax.Array, wv: jax.Array, dtype):
  """x (B, L, d); wq (d, H, hd), wk and wv (d, KV, hd) -> q (B, L, H, hd), k, v (B, L, KV, hd)
  in `dtype` (fp32 accumulation), named for remat."""
  if backend.platform() == "cpu":
    qkv = dense(x, jnp.concatenate([wq, wk, wv], axis=1), 1, dtype)
    heads = wq.shape[1]
    outs = jnp.split(qkv, [heads, heads + wk.shape[1]], axis=2)
  else:
    outs = [dense(x, w, 1, dtype) for w in (wq, wk, wv)]
  return tuple(checkpoint_name(t, name) for t, name in zip(outs, NAMES))
