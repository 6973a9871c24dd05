"""Psi-7B on a TPU v5e-256 pod, the paper's run (DESIGN.md §6):

  ~7.2B parameters (d 4096, 28 layers, 32 heads of 128, SwiGLU 11008; the vocabulary of
  256 px pointer-value sequences with 64000-code FSQ is ~193K ids, so embedding + untied
  head are 1.6B of it), global batch 512, sequence 4096 then 8192 for the last 20K steps,
  1.5M steps, WSD peak 3e-4 decaying linearly to 0 over the final 100K steps, FSDP over
  all 256 chips, full remat, splash attention, chunked cross entropy.

    python -m experiments.plan --config experiments/configs/p3sim_7b_v5e256.py
    python -m experiments.launch_pod --config experiments/configs/p3sim_7b_v5e256.py \
        --tpu NAME --zone ZONE --workdir gs://BUCKET/runs/psi7b
"""

from ml_collections import ConfigDict

from experiments.configs import common_sequence as cs
from experiments.configs import tiny


def get_config() -> ConfigDict:
  c = tiny.get_config()
  c.sequence = cs.sequence_config(image_size=256, length=4096)
  c.data = cs.data_config(store="gs://YOUR_BUCKET/p3sim/store", global_batch=512)
  c.data.update(
    dict(
      source="pipeline",
      final_seq_len=8192,
      final_seq_len_steps=20_000,
      worker_count=4,
      worker_buffer_size=2,
      read_threads=8,
    )
  )
  vocab, types = cs.vocab_fields(c.sequence)
  c.model.update(
    dict(
      vocab_size=vocab,
      num_token_types=types,
      d_model=4096,
      num_layers=28,
      num_heads=32,
      num_kv_heads=None,
      head_dim=128,
      mlp_dim=11008,
      mlp_type="swiglu",
      rope_theta=10_000.0,
      coord_scale=(16.0, 16.0, 4.0, 11.0),
      remat="full",
      scan_layers=True,
      attention="auto",
      splash_block=512,
    )
  )
  c.mesh = ConfigDict(dict(data=1, fsdp=-1, tensor=1))
  c.train.update(
    dict(
      steps=1_500_000,
      microbatches=1,
      final_microbatches=2,
      z_loss=1e-4,
      ce_chunk=512,
      log_every=50,
      peak_flops_per_device=197e12,
    )
  )
  c.schedule.update(
    dict(
      peak_lr=3e-4,
      init_lr=0.0,
      final_lr=0.0,
      total_steps=1_500_000,
      warmup_steps=5_000,
      decay_steps=100_000,
      decay="linear",
    )
  )
  c.optimizer.update(dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.1, grad_clip=1.0))
  c.checkpoint.update(dict(every=1000, keep=3, async_save=True))
  c.plan = ConfigDict(
    dict(topology="v5e:16x16", hbm_bytes=int(15.75 * 2**30), peak_flops_per_device=197e12, projected_mfu=0.5)
  )
  return c
