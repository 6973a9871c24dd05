"""MetricsWriter: one JSON line per logged step, truncation on resume, and the rewrite-whole-
file path used for object stores (gs://), exercised here on a local directory."""

import json

import pytest

from p3sim_jax.train import metrics


def _steps(workdir):
  return [json.loads(l)["step"] for l in open(workdir / "metrics.jsonl")]


@pytest.mark.parametrize("remote", [False, True])
def test_rows_resume_truncation_and_loss_curve(tmp_path, monkeypatch, remote):
  monkeypatch.setattr(metrics, "is_remote", lambda path: remote)
  w = metrics.MetricsWriter(str(tmp_path), total_steps=6)
  for s in range(1, 5):
    w.write(s, {"loss": 1.0 / s, "lr": 0.1})
  w.close()
  assert _steps(tmp_path) == [1, 2, 3, 4]
  # resumed from a checkpoint at step 2: steps 3-4 will be logged again, so they are dropped
  w = metrics.MetricsWriter(str(tmp_path), total_steps=6, start_step=2)
  assert _steps(tmp_path) == [1, 2]
  for s in range(3, 7):
    w.write(s, {"loss": 1.0 / s, "lr": 0.1})
  png = w.close()
  assert _steps(tmp_path) == [1, 2, 3, 4, 5, 6]
  assert json.loads(open(tmp_path / "metrics.jsonl").readlines()[-1])["loss"] == pytest.approx(1 / 6)
  assert png and (tmp_path / "loss_curve.png").stat().st_size > 1000
