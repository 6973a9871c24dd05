"""Psi: the decoder-only world model over pointer-value token sequences.

    h0 = E_tok[tokens] + E_mod[modality] + W_coord (positions / coord_scale) + b
    h_{l+1} = h_l + Attn(RMSNorm(h_l)) ; h_{l+1} += MLP(RMSNorm(h_{l+1}))     (L blocks)
    logits = RMSNorm(h_L) @ W_head       (untied head, fp32 logits)

Attention uses rotary embeddings over the (x, y, t, c) coordinates (rotary.py). The blocks'
parameters are stacked on a leading "layers" axis; with scan_layers the forward pass is one
lax.scan over them (one block compiled once), otherwise a Python loop over slices (same
parameters, so checkpoints are interchangeable). The remat policy wraps one block.

The same forward pass serves sampling: `hidden(..., cache, cache_index)` runs the blocks
over new tokens that attend to a KVCache (model/kv_cache.py; its layout follows
scan_layers, and the type hides it), with a write position per row.
The backend-specific forms of the projections and attention are p3sim_jax.kernels'.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from p3sim_jax.model.attention import Attention
from p3sim_jax.model.config import PsiConfig
from p3sim_jax.model.kv_cache import KVCache
from p3sim_jax.model.layers import MLP, RMSNorm, param
from p3sim_jax.model.rotary import rotary_tables
from p3sim_jax.parallel.logical import constrain

ACT = ("batch", "length", "act_embed")


def remat_policy(name: str):
  if name == "full":
    return jax.checkpoint_policies.nothing_saveable
  if name == "save_projections":
    return jax.checkpoint_policies.save_only_these_names("q_proj", "k_proj", "v_proj", "out_proj", "mlp_in", "mlp_out")
  raise ValueError(f"unknown remat policy {name!r}")


class Block(nnx.Module):
  """Pre-norm residual attention + MLP; with `stack`, parameters carry a leading layer axis."""

  def __init__(self, cfg: PsiConfig, rngs: nnx.Rngs, stack: int | None = None):
    self.attn_norm = RMSNorm(cfg.d_model, cfg, stack)
    self.attn = Attention(cfg, rngs, stack)
    self.mlp_norm = RMSNorm(cfg.d_model, cfg, stack)
    self.mlp = MLP(cfg, rngs, stack)

  def __call__(self, x, rope, cache=None, cache_index=None):
    """x (B, L, d) -> (x, what Attention returns for the cache: None without one); as in Attention."""
    a, cache = self.attn(self.attn_norm(x), rope, cache, cache_index)
    x = constrain(x + a, ACT)
    x = constrain(x + self.mlp(self.mlp_norm(x)), ACT)
    return x, cache


class Psi(nnx.Module):
  def __init__(self, cfg: PsiConfig, *, rngs: nnx.Rngs):
    d = cfg.d_model
    self.cfg = cfg
    self.token_embed = param(rngs, (cfg.vocab_size, d), ("vocab", "embed"), cfg.init_std, cfg.pdtype)
    self.modality_embed = param(rngs, (cfg.num_token_types, d), (None, "embed"), cfg.init_std, cfg.pdtype)
    self.coord_proj = param(rngs, (4, d), (None, "embed"), cfg.init_std, cfg.pdtype)
    self.coord_bias = param(None, (d,), ("norm",), 0.0, cfg.pdtype, init="zeros")
    self.blocks = Block(cfg, rngs, stack=cfg.num_layers)
    self.final_norm = RMSNorm(d, cfg)
    self.head = param(rngs, (d, cfg.vocab_size), ("embed", "vocab"), 1 / math.sqrt(d), cfg.pdtype)

  # ---- pieces the trainer and sampler use -------------------------------------------------
  def embed(self, tokens, positions, modality):
    cfg = self.cfg
    h = jnp.take(self.token_embed[...], tokens, axis=0)
    h = h + jnp.take(self.modality_embed[...], modality, axis=0)
    coords = positions.astype(jnp.float32) / jnp.asarray(cfg.coord_scale, jnp.float32)
    h = h + coords @ self.coord_proj[...].astype(jnp.float32) + self.coord_bias[...]
    return constrain(h.astype(cfg.dtype), ACT)

  def init_cache(self, batch: int, max_len: int, dtype=None) -> KVCache:
    """An empty KV cache for `batch` rows of up to `max_len` tokens (model/kv_cache.py)."""
    return KVCache.init(self.cfg, batch, max_len, dtype)

  def rotary(self, positions):
    """The rotary (cos, sin) tables for `positions` (B, L, 4), shared by all layers."""
    return rotary_tables(positions, self.cfg.sections, self.cfg.rope_theta)

  def hidden(self, tokens, positions, modality, cache=None, cache_index=None):
    """Final-normed hidden states (B, L, d_model) in the compute dtype, and the new cache.

    With a cache (from init_cache), row b's L tokens sit at indices cache_index[b] + [0, L):
    they attend to the row's first cache_index[b] cached tokens and causally to each other,
    and the cache comes back with their keys/values written there. cache_index: (B,) int32,
    one index for every row, or the Python int 0 (the cache is empty, known when tracing:
    attention reads no cache). Without one, plain causal attention; the cache is None."""
    cfg = self.cfg
    _check_inputs(tokens, positions, modality, cfg)
    x = self.embed(tokens, positions, modality)
    rope = self.rotary(positions)
    index = layer_index = None
    if cache is not None:
      if cache_index is None:
        raise ValueError("hidden: a cache needs cache_index (tokens already in it per row, or 0)")
      cache.check(cfg)
      index = jnp.broadcast_to(jnp.asarray(cache_index, jnp.int32), tokens.shape[:1])
      layer_index = 0 if isinstance(cache_index, int) and cache_index == 0 else index
    graph, stacked = nnx.split(self.blocks)

    def body(x, layer):
      state, layer_cache = layer
      return nnx.merge(graph, state)(x, rope, layer_cache, layer_index)

    if cfg.remat != "none" and cache is None:  # a cached pass (sampling) is never differentiated
      body = jax.checkpoint(body, policy=remat_policy(cfg.remat), prevent_cse=not cfg.scan_layers)
    if cfg.scan_layers:  # the layers read the stacked cache; their new (k, v) are written after the scan

      def scan_body(x, layer):
        x, out = body(x, layer)
        return x, None if out is None else out[1]

      x, new_kv = jax.lax.scan(scan_body, x, (stacked, None if cache is None else cache.layers()))
      new_cache = None if cache is None else cache.write(*new_kv, index)
    else:  # each layer writes its new (k, v) into its own buffer (in place) and returns it
      layers = []
      for i in range(cfg.num_layers):
        x, out = body(x, (jax.tree.map(lambda a, i=i: a[i], stacked), None if cache is None else cache.layer(i)))
        layers.append(None if out is None else out[0])
      new_cache = None if cache is None else cache.with_layers(layers)
    return self.final_norm(x), new_cache

  def logits(self, h):
    """fp32 logits (B, L, vocab) from hidden states."""
    out = jnp.einsum("bld,dv->blv", h, self.head[...].astype(h.dtype), preferred_element_type=jnp.float32)
    return constrain(out, ("batch", "length", "act_vocab"))

  def __call__(self, tokens, positions, modality, cache=None, cache_index=None):
    """fp32 logits (B, L, vocab); logits[:, i] predicts token i + 1. With a cache, returns
    (logits, new_cache) where the L new tokens sit at [cache_index, cache_index + L)."""
    h, new_cache = self.hidden(tokens, positions, modality, cache, cache_index)
    logits = self.logits(h)
    return logits if cache is None else (logits, new_cache)


def _check_inputs(tokens, positions, modality, cfg: PsiConfig):
  """Shape/dtype validation that works on tracers (values are checked by the data loader)."""
  if tokens.ndim != 2:
    raise ValueError(f"tokens must be (B, L), got shape {tokens.shape}")
  if positions.shape != (*tokens.shape, 4):
    raise ValueError(f"positions must be (B, L, 4) = {(*tokens.shape, 4)}, got {positions.shape}")
  if modality.shape != tokens.shape:
    raise ValueError(f"modality must be {tokens.shape}, got {modality.shape}")
  for name, a in (("tokens", tokens), ("positions", positions), ("modality", modality)):
    if not jnp.issubdtype(a.dtype, jnp.integer):
      raise TypeError(f"{name} must be an integer array, got {a.dtype}")


def init_psi(cfg: PsiConfig, seed: int = 0) -> Psi:
  """A Psi with freshly initialised parameters, initialised in one compiled call (eager
  NNX initialisation dispatches hundreds of small ops)."""
  graph, _ = nnx.split(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(0))))
  params = jax.jit(lambda k: nnx.state(Psi(cfg, rngs=nnx.Rngs(params=k))))(jax.random.key(seed))
  return nnx.merge(graph, params)
