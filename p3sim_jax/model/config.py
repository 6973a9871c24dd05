"""Psi's hyper-parameters as a frozen dataclass, built from the config file's `model` block."""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax.numpy as jnp

REMAT_POLICIES = ("full", "save_projections", "none")
ATTENTION_IMPLS = ("auto", "xla", "splash", "chunked", "blockwise", "cudnn")  # p3sim_jax/kernels/attention.py
MLP_TYPES = ("swiglu", "gelu")


@dataclasses.dataclass(frozen=True)
class PsiConfig:
  vocab_size: int
  num_token_types: int
  d_model: int
  num_layers: int
  num_heads: int
  head_dim: int
  mlp_dim: int
  num_kv_heads: int | None = None  # None: multi-head (= num_heads); fewer: grouped-query
  mlp_type: Literal["swiglu", "gelu"] = "swiglu"
  # Rotary dims per coordinate axis (x, y, t, c); each even, summing to head_dim. None: equal split.
  rope_sections: tuple[int, int, int, int] | None = None
  rope_theta: float = 10_000.0
  # The (x, y, t, c) coordinates are divided by these before the learned projection, so the
  # projection sees O(1) inputs whatever the resolution.
  coord_scale: tuple[float, float, float, float] = (16.0, 16.0, 4.0, 8.0)
  norm_eps: float = 1e-6
  init_std: float = 0.02
  compute_dtype: str = "bfloat16"
  param_dtype: str = "float32"
  remat: Literal["full", "save_projections", "none"] = "full"
  scan_layers: bool = True
  attention: Literal["auto", "xla", "splash", "chunked", "blockwise", "cudnn"] = "auto"
  attention_chunk: int = 512  # query/key block of the "chunked" and "blockwise" paths
  splash_block: int = 512  # q/kv block of the TPU splash kernel

  def __post_init__(self):
    problems = []
    if self.d_model <= 0 or self.num_layers <= 0 or self.num_heads <= 0 or self.head_dim <= 0:
      problems.append("d_model, num_layers, num_heads and head_dim must be positive")
    if self.kv_heads <= 0 or self.num_heads % self.kv_heads:
      problems.append(f"num_heads={self.num_heads} must be a multiple of num_kv_heads={self.kv_heads}")
    if self.head_dim % 2:
      problems.append(f"head_dim={self.head_dim} must be even for rotary embeddings")
    s = self.sections
    if len(s) != 4 or any(v % 2 or v < 0 for v in s) or sum(s) != self.head_dim:
      problems.append(f"rope_sections={s} must be 4 even numbers summing to head_dim={self.head_dim}")
    if self.remat not in REMAT_POLICIES:
      problems.append(f"remat={self.remat!r} not in {REMAT_POLICIES}")
    if self.attention not in ATTENTION_IMPLS:
      problems.append(f"attention={self.attention!r} not in {ATTENTION_IMPLS}")
    if self.mlp_type not in MLP_TYPES:
      problems.append(f"mlp_type={self.mlp_type!r} not in {MLP_TYPES}")
    if problems:
      raise ValueError("invalid PsiConfig: " + "; ".join(problems))

  @property
  def kv_heads(self) -> int:
    return self.num_kv_heads or self.num_heads

  @property
  def sections(self) -> tuple[int, ...]:
    if self.rope_sections is not None:
      return tuple(int(v) for v in self.rope_sections)
    pairs = self.head_dim // 2
    base = [pairs // 4] * 4
    for i in range(pairs - sum(base)):
      base[i] += 1
    return tuple(2 * b for b in base)

  @property
  def dtype(self):
    return jnp.dtype(self.compute_dtype)

  @property
  def pdtype(self):
    return jnp.dtype(self.param_dtype)

  @classmethod
  def from_config(cls, c) -> PsiConfig:
    """From an ml_collections ConfigDict (or dict); unknown keys are an error."""
    d = dict(c.to_dict() if hasattr(c, "to_dict") else c)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
      raise ValueError(f"unknown model config keys {sorted(unknown)}; known: {sorted(names)}")
    for k in ("rope_sections", "coord_scale"):
      if d.get(k) is not None:
        d[k] = tuple(d[k])
    return cls(**d)

  def param_count(self, include_embeddings: bool = True) -> int:
    """Exact parameter count of Psi (matches the module tree; tested)."""
    d, h, kv, hd, f = self.d_model, self.num_heads, self.kv_heads, self.head_dim, self.mlp_dim
    attn = d * h * hd + 2 * d * kv * hd + h * hd * d
    mlp = (3 if self.mlp_type == "swiglu" else 2) * d * f
    per_layer = attn + mlp + 2 * d  # two RMSNorm scales
    body = self.num_layers * per_layer + d  # final norm
    head = d * self.vocab_size
    embeds = self.vocab_size * d + self.num_token_types * d + 4 * d + d  # coord proj + bias
    return body + head + (embeds if include_embeddings else 0)
