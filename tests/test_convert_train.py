"""A converted real-format clip trains through the existing pipeline: store, loader, a few Psi steps."""

import json
import os

import numpy as np
import pytest

from data_pipeline.convert import ConvertConfig, convert
from data_pipeline.preprocess import preprocess
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.token_store import TokenStore
from tests.fixtures.convert import write_co3d
from tests.fixtures.psi import MICRO_MODEL

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

pytest.importorskip("cv2")


def test_converted_co3d_clips_train_psi(tmp_path):
  from data_pipeline.psi_data import make_source
  from experiments.configs import common_sequence as cs
  from experiments.configs import tiny
  from p3sim_jax import parallel
  from p3sim_jax.train.loop import train

  src = write_co3d(str(tmp_path / "co3d"), seqs=("1_a", "2_b"), n=8)
  s = convert("co3d", src, str(tmp_path / "clips"), ConvertConfig(size=32, frames_per_clip=4))
  assert s.clips == 4
  seq = cs.sequence_config(image_size=32, length=64, codebook_size=1000)  # small: compiles fast
  pre = preprocess(str(tmp_path / "clips"), str(tmp_path / "store"), reference_codecs(seq), seq)
  assert pre.written == 4 and pre.index_written
  store = TokenStore(str(tmp_path / "store"))
  assert all(store.has["depth"]) and all(store.has["flow"])  # dataset depth + geometric flow made it in

  c = tiny.get_config()
  c.sequence = seq
  c.data.update(dict(store=str(tmp_path / "store"), global_batch=8, final_seq_len=0, final_seq_len_steps=0))
  c.data.update(dict(worker_count=0, read_threads=1))
  c.model.update(MICRO_MODEL)
  c.model.vocab_size, c.model.num_token_types = cs.vocab_fields(seq)
  c.model.remat = "none"
  c.train.update(dict(steps=3, log_every=1, ce_chunk=64, microbatches=1))
  c.schedule.update(total_steps=10, warmup_steps=1, decay_steps=4)
  c.checkpoint.update(every=100, keep=1, async_save=False)
  mesh = parallel.make_mesh(c.mesh)
  out = train(c, str(tmp_path / "run"), make_source(c, mesh), mesh=mesh)
  assert out["step"] == 3
  rows = [json.loads(line) for line in open(os.path.join(tmp_path, "run", "metrics.jsonl"))]
  losses = [r["loss"] for r in rows if "loss" in r]
  assert len(losses) == 3 and np.all(np.isfinite(losses)) and losses[0] > 0
