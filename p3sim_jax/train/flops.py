"""Model FLOPs per token (the MFU numerator), PaLM appendix B convention:

    flops/token = 6 * N_matmul + 12 * n_layers * n_heads * head_dim * seq_len

N_matmul counts every weight used in a matmul (attention q/k/v/o, MLP, output head; not the
embedding lookups, norms or the 4 -> d coordinate projection). The factor 6 is forward (2)
plus backward (4). The attention term is QK^T and AV (2 * 2 * L * H * hd per token forward,
x3 for forward+backward) over the full L x L square, as in PaLM (a causal kernel skips
about half of it; we do not discount that, so MFU figures are comparable to PaLM/MaxText).
Rematerialisation is not counted: these are model FLOPs, not hardware FLOPs.
"""
from __future__ import annotations

from p3sim_jax.model import PsiConfig


def matmul_params(cfg: PsiConfig) -> int:
  d, h, kv, hd, f = cfg.d_model, cfg.num_heads, cfg.kv_heads, cfg.head_dim, cfg.mlp_dim
  attn = d * h * hd * 2 + 2 * d * kv * hd
  mlp = (3 if cfg.mlp_type == "swiglu" else 2) * d * f
  return cfg.num_layers * (attn + mlp) + d * cfg.vocab_size


def flops_per_token(cfg: PsiConfig, seq_len: int) -> float:
  return 6.0 * matmul_params(cfg) + 12.0 * cfg.num_layers * cfg.num_heads * cfg.head_dim * seq_len


def flops_per_step(cfg: PsiConfig, global_batch: int, seq_len: int) -> float:
  return flops_per_token(cfg, seq_len) * global_batch * seq_len
