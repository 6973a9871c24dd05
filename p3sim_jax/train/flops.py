"""Model FLOPs per token (the MFU numerator):

    flops/token = 6 * N_matmul + 6 * n_layers * n_heads * head_dim * seq_len     (causal)

N_matmul counts every weight used in a matmul (attention q/k/v/o, MLP, output head; not the
embedding lookups, norms or the 4 -> d coordinate projection); 6 = forward (2) + backward (4).
Attention's QK^T and AV cost 2 * 2 * L * H * hd per token forward over the full L x L
square, x3 for forward + backward = 12 * n_layers * H * hd * L (PaLM, appendix B); a causal
model needs only the lower triangle, half of that, which is what we count by default
(`causal=False` gives PaLM's figure; the 7B plan and the bench report both). Remat
recomputation is not counted: these are model FLOPs, not hardware FLOPs.
"""

from __future__ import annotations

from p3sim_jax.model import PsiConfig


def matmul_params(cfg: PsiConfig) -> int:
  d, h, kv, hd, f = cfg.d_model, cfg.num_heads, cfg.kv_heads, cfg.head_dim, cfg.mlp_dim
  attn = d * h * hd * 2 + 2 * d * kv * hd
  mlp = (3 if cfg.mlp_type == "swiglu" else 2) * d * f
  return cfg.num_layers * (attn + mlp) + d * cfg.vocab_size


def flops_per_token(cfg: PsiConfig, seq_len: int, causal: bool = True) -> float:
  attn = (6.0 if causal else 12.0) * cfg.num_layers * cfg.num_heads * cfg.head_dim * seq_len
  return 6.0 * matmul_params(cfg) + attn


def flops_per_step(cfg: PsiConfig, global_batch: int, seq_len: int, causal: bool = True) -> float:
  return flops_per_token(cfg, seq_len, causal) * global_batch * seq_len
