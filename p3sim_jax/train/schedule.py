"""Warmup-Stable-Decay learning rate and the sequence-length curriculum.

WSD (the paper: peak 3e-4, decay to 0 over the final 100K of 1.5M steps):
    step < warmup:                  lr = init + (peak - init) * step / warmup
    warmup <= step < total - decay: lr = peak
    after:                          lr decays from peak to final over `decay` steps,
                                    linearly or with a half cosine; lr(total) = final.
`step` is the optimizer step (0 for the first update). The schedule depends only on its
own fields, not on how many steps one invocation runs, so a run stopped early and resumed
sees exactly the same learning rates (train.steps is "stop here", schedule.total_steps is
"the schedule's length").
"""

from __future__ import annotations

import jax.numpy as jnp


def wsd(
  peak: float,
  total_steps: int,
  warmup_steps: int,
  decay_steps: int,
  init_value: float = 0.0,
  final_value: float = 0.0,
  decay: str = "linear",
):
  if warmup_steps < 0 or decay_steps < 0 or warmup_steps + decay_steps > total_steps:
    raise ValueError(f"need warmup_steps ({warmup_steps}) + decay_steps ({decay_steps}) <= total_steps ({total_steps})")
  if decay not in ("linear", "cosine"):
    raise ValueError(f"decay must be 'linear' or 'cosine', got {decay!r}")
  decay_start = total_steps - decay_steps

  def schedule(step):
    s = jnp.asarray(step, jnp.float32)
    warm = init_value + (peak - init_value) * s / max(warmup_steps, 1)
    frac = jnp.clip((s - decay_start) / max(decay_steps, 1), 0.0, 1.0)
    if decay == "cosine":
      shape = 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    else:
      shape = 1.0 - frac
    decayed = final_value + (peak - final_value) * shape
    return jnp.where(s < warmup_steps, warm, jnp.where(s < decay_start, peak, decayed))

  return schedule


def from_config(c):
  return wsd(
    peak=c.peak_lr,
    total_steps=c.total_steps,
    warmup_steps=c.warmup_steps,
    decay_steps=c.decay_steps,
    init_value=c.init_lr,
    final_value=c.final_lr,
    decay=c.decay,
  )


def seq_len_at(step: int, seq_len: int, final_seq_len: int, final_steps: int, total_steps: int) -> int:
  """Sequence length for (0-based) step: `seq_len`, then `final_seq_len` for the last
  `final_steps` steps of the schedule (the paper: 4096, then 8192 for the final 20K)."""
  if final_steps and final_seq_len and step >= total_steps - final_steps:
    return final_seq_len
  return seq_len
