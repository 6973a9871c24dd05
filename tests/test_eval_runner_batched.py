"""The runner with a batch predictor (`predict_many`): the same records as one item at a
time, failures still by name, and resumption after a batch (an item is written when its
batch is done)."""

import json
import os

import pytest

from p3sim_jax.eval.predictors import make_predictor
from p3sim_jax.eval.runner import evaluate
from tests.fixtures.eval import editbench, scorer  # noqa: F401  (fixtures)


class BatchWarp:
  """warp_holes with predict_many; records each call's size and pad_to. stop_after: raise
  KeyboardInterrupt on that call (an interrupted run)."""

  name = "warp_holes"

  def __init__(self, stop_after: int | None = None):
    self.warp, self.calls, self.stop_after = make_predictor("warp_holes"), [], stop_after

  def predict(self, inputs):
    raise AssertionError("a batch predictor must get batches")

  def predict_many(self, inputs, *, pad_to=None):
    if self.stop_after is not None and len(self.calls) == self.stop_after:
      raise KeyboardInterrupt
    self.calls.append((len(inputs), pad_to))
    out = []
    for inp in inputs:
      try:
        out.append(self.warp.predict(inp))
      except Exception as e:
        out.append(e)
    return out


def _records(out):
  with open(os.path.join(out, "items.jsonl")) as f:
    return {r["name"]: r for r in map(json.loads, f)}


def test_batches_score_as_one_at_a_time(editbench, scorer, tmp_path):  # noqa: F811
  one = evaluate(editbench, str(tmp_path / "one"), scorer, predictor=make_predictor("warp_holes"), grid_items=0)
  pred = BatchWarp()
  many = evaluate(editbench, str(tmp_path / "many"), scorer, predictor=pred, grid_items=0, batch_items=2)
  assert pred.calls == [(2, 2), (1, 2)]  # item_broken fails to load: 3 items in batches of 2
  assert _records(str(tmp_path / "one")) == _records(str(tmp_path / "many"))
  assert many["failed_items"] == one["failed_items"] == ["item_1", "item_broken"]  # item_1: no depth
  assert many["psnr"] == one["psnr"]


def test_a_run_stopped_between_batches_resumes_after_the_last_one(editbench, scorer, tmp_path):  # noqa: F811
  out = str(tmp_path / "out")
  with pytest.raises(KeyboardInterrupt):
    evaluate(editbench, out, scorer, predictor=BatchWarp(stop_after=1), grid_items=0, batch_items=2)
  first = _records(out)
  assert set(first) == {"item_0"}  # batch 1 (item_0, item_1 without depth) written, batch 2 not
  again = BatchWarp()
  agg = evaluate(editbench, out, scorer, predictor=again, grid_items=0, batch_items=2)
  assert again.calls == [(2, 2)]  # item_1 (failed before) and item_2; item_0 is not redone
  assert set(_records(out)) == {"item_0", "item_2"} and agg["items"] == 2
