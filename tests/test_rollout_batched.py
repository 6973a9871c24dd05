"""experiments.rollout with several trajectories (clips x futures) stepped together in
batched simulator steps: each trajectory's records equal those of rolling it out alone
(batch_items=1), futures differ, and every trajectory writes its own files."""

import json
import os

import numpy as np
import pytest

import experiments.rollout as rollout_mod
from experiments.configs import rollout as rollout_config
from p3sim_jax.simulator import build
from tests.fixtures import tiny_sim

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess


@pytest.fixture()
def patched(monkeypatch):
  sim = tiny_sim.tiny_simulator()
  monkeypatch.setattr(build, "build_simulator", lambda config, **kw: (sim, 0))
  return sim


def _config(batch_items: int):
  c = rollout_config.get_config()
  c.pretrain.sequence = tiny_sim.simulate_config().pretrain.sequence  # 64 px, the tiny simulator's
  c.clip.case, c.clip.count, c.clip.frames = "joint", 2, 3
  c.rollout.steps, c.rollout.futures, c.batch_items = 2, 2, batch_items
  return c


def _steps(out, name):
  return json.loads((out / name / "metrics.json").read_text())["steps"]


def test_batched_trajectories_equal_one_at_a_time(patched, tmp_path):
  batched = rollout_mod.rollout(_config(4), str(tmp_path / "b"))
  alone = rollout_mod.rollout(_config(1), str(tmp_path / "a"))
  assert alone["batch_items"] == 1 and len(alone["trajectories"]) == 4
  names = ["joint_000_future0", "joint_000_future1", "joint_001_future0", "joint_001_future1"]
  assert [s["clip"] for s in batched["trajectories"]] == ["joint_000", "joint_000", "joint_001", "joint_001"]
  assert batched["batch_items"] == 4 and batched["futures"] == 2
  for name in names:
    assert os.path.isfile(tmp_path / "b" / name / "rollout.png")
    got, want = _steps(tmp_path / "b", name), _steps(tmp_path / "a", name)
    assert (
      [s["layout"] for s in got]
      == [s["layout"] for s in want]
      == [
        {"context": 0, "target": 1, "anchor": None},
        {"context": 1, "target": 2, "anchor": 0},
      ]
    )
    assert [s["evidence"] for s in got] == [s["evidence"] for s in want]
    # the same draws; PSNR to the float rounding of the codecs' batched calls
    np.testing.assert_allclose([s["psnr"] for s in got], [s["psnr"] for s in want], rtol=1e-5)
    assert [s["timings"]["batch"] for s in got] == [4, 4] and [s["timings"]["batch"] for s in want] == [1, 1]
  # the two futures of a clip are different rollouts
  f0, f1 = _steps(tmp_path / "b", names[0]), _steps(tmp_path / "b", names[1])
  assert f0[0]["psnr"] != f1[0]["psnr"]


def test_one_trajectory_writes_where_it_always_did(patched, tmp_path):
  c = _config(8)
  c.clip.count, c.rollout.futures, c.rollout.steps = 1, 1, 1
  summary = rollout_mod.rollout(c, str(tmp_path / "one"))
  assert summary["clip"] == "joint_000" and summary["steps"] == 1
  assert os.path.isfile(tmp_path / "one" / "metrics.json") and os.path.isfile(tmp_path / "one" / "rollout.png")
  with pytest.raises(ValueError, match="clip.count must be 1"):
    c.clip.path, c.clip.count = "/some/clip", 2
    rollout_mod.rollout(c, str(tmp_path / "bad"))
