"""Held-out loss inside training: disjoint clips, fixed batches, the logged value recomputed."""

import json
import os

import numpy as np
import pytest

from data_pipeline.clip_format import save_clip
from data_pipeline.preprocess import preprocess
from data_pipeline.psi_data import make_heldout, make_source
from data_pipeline.random_clips import random_clip
from data_pipeline.reference_codec import reference_codecs
from experiments.configs import common_sequence as cs
from experiments.configs import tiny
from p3sim_jax import parallel
from p3sim_jax.train.checkpoint import Checkpointer
from p3sim_jax.train.heldout import evaluate
from p3sim_jax.train.loop import _setup_and_steps, train
from tests.fixtures.data import tiny_config
from tests.fixtures.psi import MICRO_MODEL

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess


def _store(root, prefix, seeds):
  seq = tiny_config().sequence
  for s in seeds:
    save_clip(random_clip(s, 64, 5), os.path.join(root, "clips", f"{prefix}_{s:03d}"))
  preprocess(os.path.join(root, "clips"), os.path.join(root, "store"), reference_codecs(seq), seq)
  return os.path.join(root, "store")


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
  root = tmp_path_factory.mktemp("heldout")
  return _store(str(root / "train"), "train", range(4)), _store(str(root / "held"), "held", range(100, 103))


def _config(train_store, held_store, workdir_steps=4):
  c = tiny.get_config()
  small = tiny_config(train_store)
  c.sequence, c.data = small.sequence, small.data
  c.data.update(dict(source="pipeline", final_seq_len=0, final_seq_len_steps=0))
  vocab, types = cs.vocab_fields(c.sequence)
  c.model.update({**MICRO_MODEL, "vocab_size": vocab, "num_token_types": types, "remat": "none"})
  c.train.update(dict(steps=workdir_steps, log_every=2, ce_chunk=256))
  c.schedule.update(total_steps=10, warmup_steps=2, decay_steps=4)
  c.checkpoint.update(every=2, keep=5, async_save=False)
  c.heldout.update(dict(store=held_store, every=2, batches=2, seed=7))
  return c


def test_heldout_clips_must_not_be_training_clips(stores):
  train_store, _ = stores
  config = _config(train_store, train_store)
  with pytest.raises(ValueError, match="shares 4 clips"):
    make_heldout(config, parallel.make_mesh(config.mesh), None)


def test_heldout_loss_is_logged_and_equals_a_recomputation(stores, tmp_path):
  config = _config(*stores)
  mesh = parallel.make_mesh(config.mesh)
  heldout = make_heldout(config, mesh, None)
  first = heldout.batches(256)
  assert heldout.batches(256) is first and len(first) == 2  # fixed set, built once
  workdir = str(tmp_path / "run")
  summary = train(config, workdir, make_source(config, mesh), mesh=mesh, heldout=heldout)
  rows = {r["step"]: r for r in map(json.loads, open(os.path.join(workdir, "metrics.jsonl")))}
  assert "heldout/loss" in rows[2] and "heldout/loss" in rows[4]
  assert summary["heldout_loss"] == rows[4]["heldout/loss"]
  for s in (2, 4):
    assert np.isfinite(rows[s]["heldout/loss"]) and 0 < rows[s]["heldout/loss"] < 2 * np.log(config.model.vocab_size)
  assert any(k.startswith("heldout/loss/") for k in rows[4])
  # the value logged at step 2 is the loss of step 2's parameters on those batches
  setup, compiled = _setup_and_steps(config, mesh)  # the run's own (compiled) setup
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False)
  state = ckpt.restore(2, setup.abstract_state(), make_source(config, mesh))
  ckpt.close()
  again = evaluate(compiled["heldout"], state["params"], first, ["a"] * config.model.num_token_types)
  np.testing.assert_allclose(again["heldout/loss"], rows[2]["heldout/loss"], rtol=1e-5)
