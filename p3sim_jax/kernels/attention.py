"""Causal self-attention kernels, one maths: softmax(q k^T / sqrt(hd) + causal mask) v.

q (B, L, H, hd), k and v (B, L, KV, hd) with H a multiple of KV (grouped-query attention);
the result is (B, L, H, hd) in q's dtype. `causal_attention(q, k, v, impl, ...)` runs one of
(PsiConfig.attention):

- "xla":       jax.nn.dot_product_attention (bf16 in, fp32 logits and softmax).
- "chunked":   queries in blocks of `chunk`, each attending only to its causal key prefix:
               skips the masked half of the square, live logits O(chunk * L). Same maths
               as "xla".
- "blockwise": the same blocks with a custom VJP (blockwise_attention.py) whose every
               matmul is in the form XLA:CPU runs fastest.
- "splash":    the Pallas TPU splash kernel (block-sparse causal, never materialises L x L),
               run per shard under shard_map; off TPU it runs in Pallas interpret mode, slow
               but checkable against "xla".
- "cudnn":     jax.nn.dot_product_attention(implementation="cudnn"), cuDNN's fused (flash)
               kernel (bf16 or fp16). Where it does not apply (not a GPU, another dtype, a
               head dim this GPU's cuDNN does not take, no cuDNN) it falls back to
               "chunked", with one log line per reason.
- "auto":      splash on TPU, blockwise on CPU, cudnn on GPU (kernels.backend.platform()).

"chunked" and "blockwise" need L to be a multiple of `chunk` and longer than it; otherwise
they run "xla" (one block is the whole square anyway).
"""

from __future__ import annotations

import functools
import logging
import math

import jax
import jax.numpy as jnp

from p3sim_jax.kernels import backend
from p3sim_jax.kernels.blockwise_attention import blockwise_causal_attention
from p3sim_jax.parallel import logical

AUTO = {"tpu": "splash", "cpu": "blockwise", "gpu": "cudnn"}
CUDNN_DTYPES = (jnp.bfloat16, jnp.float16)


def kernel_for(impl: str) -> str:
  """The kernel `impl` names on this backend ("auto" resolved; unknown platforms: chunked)."""
  return AUTO.get(backend.platform(), "chunked") if impl == "auto" else impl


def causal_attention(q, k, v, impl: str, *, chunk: int, splash_block: int):
  impl = kernel_for(impl)
  if impl == "splash":
    return _splash_attention(q, k, v, splash_block)
  if impl == "cudnn":
    out = _cudnn_attention(q, k, v)
    if out is not None:
      return out
    impl = "chunked"
  if impl == "chunked":
    return _chunked_attention(q, k, v, chunk)
  if impl == "blockwise":
    return _blockwise_attention(q, k, v, chunk)
  if impl == "xla":
    return _xla_attention(q, k, v)
  raise ValueError(f"unknown attention kernel {impl!r}")


def _xla_attention(q, k, v, mask=None):
  if mask is None:
    return jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation="xla")
  return jax.nn.dot_product_attention(q, k, v, mask=mask, implementation="xla")


# ---- GPU: cuDNN -------------------------------------------------------------------------------
def cudnn_unsupported(q) -> str | None:
  """Why the cuDNN kernel cannot run this call, as far as the platform and dtype tell (None:
  try it; jax checks the head dim for the GPU at hand and the cuDNN version itself)."""
  if backend.platform() != "gpu":
    return f"the platform is {backend.platform()!r}, not a GPU"
  if q.dtype not in CUDNN_DTYPES:
    return f"compute dtype {q.dtype} (cuDNN attention takes bfloat16 or float16)"
  return None


def fused_attention(q, k, v, implementation: str):
  """The GPU path's call: causal jax.nn.dot_product_attention with `implementation` ("cudnn";
  tests run the same call with "xla")."""
  return jax.nn.dot_product_attention(q, k, v, is_causal=True, implementation=implementation)


def _cudnn_attention(q, k, v):
  """cuDNN's kernel, or None where it does not apply (logged once per reason)."""
  reason = cudnn_unsupported(q)
  if reason is None:
    try:
      return fused_attention(q, k, v, "cudnn")
    except (NotImplementedError, RuntimeError) as e:  # raised while tracing: head dim, no cuDNN
      reason = f"{type(e).__name__}: {e}"
  _log_fallback_once(reason)
  return None


@functools.cache
def _log_fallback_once(reason: str) -> None:
  logging.warning('attention "cudnn" falls back to the XLA "chunked" path: %s', reason)


# ---- CPU / XLA: blocks of queries ----------------------------------------------------------------
def _chunked_attention(q, k, v, chunk: int):
  """Causal attention in query blocks that skip fully masked key blocks.

  Query block i attends only to keys [0, (i + 1) * chunk) (a static prefix, so the loop is
  unrolled at trace time), which skips the (n - 1) / 2n of the L x L square above the
  diagonal and keeps the live logits at (chunk x prefix) per block instead of L x L.
  Same maths as "xla" (fp32 logits and softmax)."""
  length = q.shape[1]
  if length % chunk or length <= chunk:
    return _xla_attention(q, k, v)
  outs = []
  for i in range(length // chunk):
    stop = (i + 1) * chunk
    q_pos = i * chunk + jnp.arange(chunk)
    mask = (jnp.arange(stop)[None, :] <= q_pos[:, None])[None, None]  # (1, 1, chunk, stop)
    outs.append(_xla_attention(q[:, i * chunk : stop], k[:, :stop], v[:, :stop], mask=mask))
  return jnp.concatenate(outs, axis=1)


def _repeat_kv_heads(q, k, v):
  """Grouped-query attention for kernels that want one key/value head per query head."""
  if k.shape[2] == q.shape[2]:
    return k, v
  rep = q.shape[2] // k.shape[2]
  return jnp.repeat(k, rep, axis=2), jnp.repeat(v, rep, axis=2)


def _blockwise_attention(q, k, v, chunk: int):
  length = q.shape[1]
  if length % chunk or length <= chunk:
    return _xla_attention(q, k, v)
  k, v = _repeat_kv_heads(q, k, v)
  return blockwise_causal_attention(q, k, v, chunk)


# ---- TPU: splash -------------------------------------------------------------------------------
@functools.lru_cache(maxsize=16)
def _splash_kernel(num_heads: int, length: int, block: int, interpret: bool):
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_kernel as sk
  from jax.experimental.pallas.ops.tpu.splash_attention import splash_attention_mask as sm

  block = min(block, length)
  sizes = sk.BlockSizes(
    block_q=block,
    block_kv=block,
    block_kv_compute=block,
    block_q_dkv=block,
    block_kv_dkv=block,
    block_kv_dkv_compute=block,
    block_q_dq=block,
    block_kv_dq=block,
  )
  mask = sm.MultiHeadMask([sm.CausalMask((length, length)) for _ in range(num_heads)])
  return sk.make_splash_mha(mask, block_sizes=sizes, head_shards=1, q_seq_shards=1, interpret=interpret)


def _splash_attention(q, k, v, block: int):
  """Splash kernel per (batch shard, head shard), q pre-scaled (splash does not scale)."""
  interpret = backend.platform() != "tpu"
  scale = 1.0 / math.sqrt(q.shape[-1])
  k, v = _repeat_kv_heads(q, k, v)

  def local(q, k, v):  # (b, L, h, hd) per shard
    kernel = _splash_kernel(q.shape[2], q.shape[1], block, interpret)
    qh, kh, vh = (t.swapaxes(1, 2) for t in (q * jnp.asarray(scale, q.dtype), k, v))
    out = jax.vmap(kernel)(qh, kh, vh)
    return out.swapaxes(1, 2).astype(q.dtype)

  ctx = logical.active()
  if ctx is None:
    return local(q, k, v)
  mesh, rules = ctx
  spec = logical.logical_to_spec(("batch", None, "act_heads", None), rules, mesh)
  return jax.shard_map(local, mesh=mesh, in_specs=(spec, spec, spec), out_specs=spec, check_vma=False)(q, k, v)
