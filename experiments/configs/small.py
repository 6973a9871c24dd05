"""Small Psi (~31M parameters): the CPU speed benchmark's model and a single-host GPU/TPU
starting point.

    python -m experiments.bench.train_step            # uses this config
    python -m experiments.pretrain --config experiments/configs/small.py --workdir runs/small

tiny.py's recipe (over base.py) with a wider, deeper model and the CPU settings below.
"""

from experiments.configs import tiny


def get_config():
  c = tiny.get_config()
  # remat "none": on a CPU host memory is plentiful and recomputation is pure overhead.
  # scan_layers False: with a layer scan and no remat, every layer's residuals are written
  # into stacked buffers and sliced back out in the backward loop (dynamic-update-slice /
  # dynamic-slice copies, ~10% of the step on CPU); 8 unrolled layers compile in ~25 s.
  c.model.update(
    dict(
      d_model=512,
      num_layers=8,
      num_heads=8,
      head_dim=64,
      mlp_dim=1536,
      rope_theta=1000.0,
      remat="none",
      attention_chunk=256,
      scan_layers=False,
    )
  )
  c.data.global_batch = 8
  c.data.final_seq_len = 0
  c.data.final_seq_len_steps = 0
  # 4 microbatches of 2 sequences: on CPU the per-microbatch working set (2048 tokens; the
  # (2048, 3072) MLP activations, the attention blocks) stays in cache, which made the step
  # ~1.35x faster here than one batch of 8 (experiments/bench/train_step.py).
  c.train.update(dict(steps=2000, microbatches=4, ce_chunk=512, log_every=20))
  c.schedule.update(dict(peak_lr=1e-3, total_steps=2000, warmup_steps=100, decay_steps=400))
  c.checkpoint.update(dict(every=500))
  return c
