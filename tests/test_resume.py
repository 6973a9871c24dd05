"""Bit-exact resume: a run preempted (SIGTERM) after step 3 and resumed to step 6 logs the
same steps 4-6, and ends with the same parameters, as one uninterrupted 6-step run."""

import json
import os
import signal

import jax
import numpy as np
import pytest

from data_pipeline.psi_data import make_source
from p3sim_jax import parallel
from p3sim_jax.train.checkpoint import Checkpointer
from p3sim_jax.train.loop import train
from p3sim_jax.train.state import build
from tests.fixtures.psi import micro_config

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess


class _SigtermAt:
  """Wraps a source; sends this process SIGTERM when batch `at` is drawn (like a preemption)."""

  def __init__(self, source, at):
    self.source, self.at = source, at

  def __getattr__(self, name):
    return getattr(self.source, name)

  def next_batch(self, seq_len):
    if self.source.next_index == self.at:
      os.kill(os.getpid(), signal.SIGTERM)
    return self.source.next_batch(seq_len)


def _rows(workdir):
  return {r["step"]: r for r in map(json.loads, open(os.path.join(workdir, "metrics.jsonl")))}


def _final_params(config, workdir):
  mesh = parallel.make_mesh(config.mesh)
  setup = build(config, mesh)
  ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), async_save=False)
  source = make_source(config, mesh)
  state = ckpt.restore(ckpt.latest_step(), setup.abstract_state(), source)
  ckpt.close()
  return jax.device_get(state["params"]), source.get_state()


def test_interrupted_and_resumed_run_is_bit_identical(tmp_path):
  config = micro_config()
  config.train.log_every = 1
  mesh = parallel.make_mesh(config.mesh)
  full, part = str(tmp_path / "full"), str(tmp_path / "part")

  out = train(config, full, make_source(config, mesh), mesh=mesh)
  assert out["step"] == 6 and not out["preempted"]

  # first invocation: SIGTERM while drawing batch 3 -> finishes step 3, saves, exits
  out = train(config, part, _SigtermAt(make_source(config, mesh), at=2), mesh=mesh)
  assert out["preempted"] and out["step"] == 3
  # the same command again resumes from the checkpoint
  out = train(config, part, make_source(config, mesh), mesh=mesh)
  assert out["step"] == 6 and not out["preempted"]

  a, b = _rows(full), _rows(part)
  assert sorted(b) == [1, 2, 3, 4, 5, 6]
  for s in (4, 5, 6):
    for k in ("loss", "grad_norm", "param_norm", "lr", "z_loss"):
      assert a[s][k] == b[s][k], (s, k, a[s][k], b[s][k])
  pa, da = _final_params(config, full)
  pb, db = _final_params(config, part)
  assert da == db == {"next_index": 6, "seed": config.data.seed}
  for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
    np.testing.assert_array_equal(x, y)
  assert os.path.exists(os.path.join(part, "loss_curve.png"))
  assert any(f.startswith("events") for f in os.listdir(os.path.join(part, "tensorboard")))

  # the run's own config is in the workdir; resuming it with another model fails up front,
  # naming the field, instead of as an orbax shape error
  saved = json.load(open(os.path.join(part, "config.json")))
  assert saved["model"]["d_model"] == config.model.d_model
  other = micro_config()
  other.model.d_model = 2 * config.model.d_model
  with pytest.raises(ValueError, match="d_model: run"):
    train(other, part, make_source(other, mesh), mesh=mesh)
