"""Tiny Psi for CPU (8 simulated devices): a few minutes end to end.

    python -m experiments.pretrain --config experiments/configs/tiny.py --workdir runs/tiny
"""
from ml_collections import ConfigDict


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.seed = 0
  c.model = ConfigDict(dict(
      vocab_size=256, num_token_types=4, d_model=128, num_layers=2, num_heads=4,
      num_kv_heads=None, head_dim=32, mlp_dim=384, mlp_type="swiglu", rope_sections=None,
      rope_theta=100.0, coord_scale=(16.0, 16.0, 4.0, 8.0), norm_eps=1e-6, init_std=0.02,
      compute_dtype="bfloat16", param_dtype="float32", remat="full", scan_layers=True,
      attention="auto", attention_chunk=128, splash_block=512))
  c.mesh = ConfigDict(dict(data=1, fsdp=-1, tensor=1))
  c.data = ConfigDict(dict(
      # "synthetic_tokens": p3sim_jax.train.synthetic_tokens (deterministic stand-in);
      # "pipeline": the grain loader over the token store (data_pipeline), when available.
      source="synthetic_tokens", seed=0, global_batch=16,
      seq_len=256, final_seq_len=512, final_seq_len_steps=40,
      grid=4, frames=3, codebook=64))
  c.train = ConfigDict(dict(
      steps=300,                 # stop after this step (a later run can continue)
      microbatches=2, final_microbatches=0, z_loss=1e-4, ce_chunk=128, log_every=10,
      peak_flops_per_device=0.0))  # 0: MFU not logged (unknown peak on CPU)
  c.schedule = ConfigDict(dict(
      peak_lr=3e-3, init_lr=0.0, final_lr=0.0, total_steps=300, warmup_steps=20,
      decay_steps=60, decay="linear"))
  c.optimizer = ConfigDict(dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.1, grad_clip=1.0))
  c.checkpoint = ConfigDict(dict(every=100, keep=3, async_save=True))
  return c
