"""Tiny Psi for CPU (8 simulated devices), a few minutes end to end, on the quickstart's
token store (synthetic world -> reference codecs -> store; see README):

    python -m experiments.pretrain --config experiments/configs/tiny.py --workdir runs/tiny

Without a store, --config.data.source=synthetic_tokens trains on the deterministic
stand-in sequences of p3sim_jax.train.synthetic_tokens (same batch structure).
"""

from ml_collections import ConfigDict

from experiments.configs import common_sequence as cs


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.seed = 0
  # The model's language and its loader (shared with experiments.preprocess's data_cpu.py).
  c.sequence = cs.sequence_config(image_size=128, length=1024, codebook_size=1000)
  c.data = cs.data_config(store="runs/quickstart/store", global_batch=8)
  c.data.update(
    dict(
      # "pipeline": data_pipeline's grain loader over the token store at data.store;
      # "synthetic_tokens": p3sim_jax.train.synthetic_tokens (stand-in, no store needed).
      source="pipeline",
      # sequence-length curriculum: sequence.length, then final_seq_len for the last
      # final_seq_len_steps steps of the schedule (0: off)
      final_seq_len=2048,
      final_seq_len_steps=20,
      worker_count=0,
      synthetic=dict(grid=4, frames=3, codebook=64),
    )
  )
  vocab, types = cs.vocab_fields(c.sequence)
  c.model = ConfigDict(
    dict(
      vocab_size=vocab,
      num_token_types=types,
      d_model=128,
      num_layers=2,
      num_heads=4,
      num_kv_heads=None,
      head_dim=32,
      mlp_dim=384,
      mlp_type="swiglu",
      rope_sections=None,
      rope_theta=100.0,
      coord_scale=(8.0, 8.0, 4.0, 11.0),
      norm_eps=1e-6,
      init_std=0.02,
      compute_dtype="bfloat16",
      param_dtype="float32",
      remat="full",
      scan_layers=True,
      attention="auto",
      attention_chunk=256,
      splash_block=512,
    )
  )
  c.mesh = ConfigDict(dict(data=1, fsdp=-1, tensor=1))
  c.train = ConfigDict(
    dict(
      steps=150,  # stop after this step (a later run can continue)
      microbatches=1,
      final_microbatches=0,
      z_loss=1e-4,
      ce_chunk=256,
      log_every=10,
      # MFU denominator: a 2-core CPU's bf16->fp32 matmul peak (~900 GFLOP/s quoted for this
      # machine; experiments.bench.train_step measures it in place, 500-900 seen) shared by
      # the 8 simulated devices. Set it for your machine; 0 turns MFU logging off.
      peak_flops_per_device=900e9 / 8,
    )
  )
  c.schedule = ConfigDict(
    dict(peak_lr=3e-3, init_lr=0.0, final_lr=0.0, total_steps=150, warmup_steps=10, decay_steps=40, decay="linear")
  )
  c.optimizer = ConfigDict(dict(b1=0.9, b2=0.95, eps=1e-8, weight_decay=0.1, grad_clip=1.0))
  c.checkpoint = ConfigDict(dict(every=50, keep=3, async_save=True))
  # Held-out loss every `every` steps on `batches` fixed batches of a token store built from
  # clips never trained on (experiments.preprocess on held-out seeds); "" or every=0: off.
  c.heldout = ConfigDict(dict(store="", every=0, batches=2, seed=1))
  # experiments.plan: a quick ahead-of-time compile of this config for a small TPU slice
  c.plan = ConfigDict(
    dict(topology="v5e:2x2", hbm_bytes=int(15.75 * 2**30), peak_flops_per_device=197e12, projected_mfu=0.5)
  )
  return c
