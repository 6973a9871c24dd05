"""Tiny Psi for CPU (8 simulated devices), a few minutes end to end, on the quickstart's
token store (synthetic world -> reference codecs -> store; see README):

    python -m experiments.pretrain --config experiments/configs/tiny.py --workdir runs/tiny

Without a store, --config.data.source=synthetic_tokens trains on the deterministic
stand-in sequences of p3sim_jax.train.synthetic_tokens (same batch structure).

Over experiments/configs/base.py (which documents every field): 128 px sequences of 1024
tokens (2048 for the last 20 steps) with a codebook of 1000, a 1.4M-parameter model, 150 steps.
"""

from ml_collections import ConfigDict

from experiments.configs import base


def get_config() -> ConfigDict:
  c = base.get_config()
  c.model.update(
    dict(
      d_model=128,
      num_layers=2,
      num_heads=4,
      head_dim=32,
      mlp_dim=384,
      rope_theta=100.0,
      coord_scale=(8.0, 8.0, 4.0, 11.0),
    )
  )
  base.set_sequence(c, image_size=128, length=1024, codebook_size=1000)
  c.data.update(
    dict(store="runs/quickstart/store", global_batch=8, worker_count=0, final_seq_len=2048, final_seq_len_steps=20)
  )
  c.train.update(dict(steps=150, ce_chunk=256, log_every=10))
  c.schedule.update(dict(peak_lr=3e-3, total_steps=150, warmup_steps=10, decay_steps=40))
  c.checkpoint.every = 50
  c.plan.topology = "v5e:2x2"  # experiments.plan: a quick ahead-of-time compile for a small TPU slice
  return c
