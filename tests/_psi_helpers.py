"""Small shared builders for the Psi / training tests (not a test module)."""

from __future__ import annotations

from ml_collections import ConfigDict

from p3sim_jax.model import PsiConfig
from p3sim_jax.train.synthetic_tokens import SyntheticTokenSource

MICRO_MODEL = dict(
  vocab_size=128,
  num_token_types=4,
  d_model=32,
  num_layers=2,
  num_heads=4,
  head_dim=8,
  mlp_dim=64,
  rope_theta=100.0,
  attention="xla",
  compute_dtype="float32",
)  # fp32 so equivalence tests can be tight


def micro_cfg(**kw) -> PsiConfig:
  return PsiConfig(**{**MICRO_MODEL, **kw})


def micro_batch(batch=4, seq_len=32, seed=0, index=0):
  src = SyntheticTokenSource(seed=seed, global_batch=batch, grid=2, frames=3, codebook=16)
  return src.host_batch(index, seq_len)


def micro_config(**train) -> ConfigDict:
  from experiments.configs import tiny

  c = tiny.get_config()
  c.model.update(MICRO_MODEL)
  c.model.attention = "xla"
  c.sequence.length = 32
  c.data.update(dict(source="synthetic_tokens", global_batch=8, final_seq_len=0, final_seq_len_steps=0))
  c.data.synthetic.update(dict(grid=2, codebook=16))
  # one CE chunk and no remat keep compiles short (both paths are tested in test_model/test_train)
  c.model.remat = "none"
  c.train.update({**dict(steps=6, microbatches=1, log_every=1, ce_chunk=32), **train})
  c.schedule.update(total_steps=10, warmup_steps=2, decay_steps=4)
  c.checkpoint.update(every=100, keep=2)
  return c
