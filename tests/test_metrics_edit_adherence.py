"""Edit adherence: IoU by hand, mask sources (ground truth, SAM via a stand-in predictor)."""

import numpy as np
import pytest

from p3sim_jax.eval.edit_adherence import GroundTruthMasks, SamMasks, edit_adherence, make_mask_source, mask_iou
from p3sim_jax.eval.items import EvalItem, Prediction, PredictorInput
from tests.fixtures.eval import FakeSam


def _item(target_seg=None, labels=(1,), target_points=None):
  H = W = 8
  inp = PredictorInput(
    name="x",
    source_rgb=np.zeros((1, H, W, 3), np.float32),
    source_poses=np.eye(4)[None],
    K=np.eye(3),
    target_pose=np.eye(4),
  )
  return EvalItem(
    inputs=inp,
    target_rgb=np.zeros((H, W, 3), np.float32),
    prediction_file="x.png",
    target_seg=target_seg,
    edit_labels=labels,
    target_points=target_points,
  )


def test_iou_by_hand():
  a = np.zeros((4, 4), bool)
  a[:2, :2] = True  # 4 pixels
  b = np.zeros((4, 4), bool)
  b[1:3, 1:3] = True  # 4 pixels, 1 shared
  assert mask_iou(a, b) == pytest.approx(1 / 7)
  assert mask_iou(a, a) == 1.0
  assert mask_iou(np.zeros((4, 4), bool), np.zeros((4, 4), bool)) == 1.0  # benchmark's convention
  with pytest.raises(ValueError, match="shapes differ"):
    mask_iou(a, b[:3])


def test_ground_truth_masks_mean_over_edited_labels():
  tseg = np.zeros((8, 8), np.int32)
  tseg[:4, :4] = 1
  tseg[4:, 4:] = 2
  pseg = np.zeros((8, 8), np.int32)
  pseg[:4, :2] = 1
  pseg[4:, 4:] = 2
  ea = edit_adherence(_item(tseg, labels=(1, 2)), Prediction(rgb=np.zeros((8, 8, 3)), seg=pseg), GroundTruthMasks())
  assert ea == pytest.approx((0.5 + 1.0) / 2)
  # No predicted labels -> undefined (NaN), never a silent zero.
  assert np.isnan(edit_adherence(_item(tseg), Prediction(rgb=np.zeros((8, 8, 3))), GroundTruthMasks()))
  assert np.isnan(
    edit_adherence(_item(tseg, labels=()), Prediction(rgb=np.zeros((8, 8, 3)), seg=pseg), GroundTruthMasks())
  )


def test_sam_masks_prompt_with_points_and_pick_best_score():
  fake = FakeSam()
  src = SamMasks(predictor_factory=lambda: fake, track_points=lambda item, pred: np.array([[3.0, 3.0]]))
  item = _item(target_points=np.array([[2.0, 2.0], [4.0, 4.0]]))
  ea = edit_adherence(item, Prediction(rgb=np.zeros((8, 8, 3), np.float32)), src)
  assert ea == 1.0  # both discs centred at (3, 3)
  np.testing.assert_array_equal(fake.calls[0], [[2.0, 2.0], [4.0, 4.0]])
  np.testing.assert_array_equal(fake.calls[1], [[3.0, 3.0]])
  src2 = SamMasks(predictor_factory=lambda: FakeSam(), track_points=lambda item, pred: np.array([[6.0, 6.0]]))
  assert edit_adherence(item, Prediction(rgb=np.zeros((8, 8, 3), np.float32)), src2) < 0.3


def test_make_mask_source():
  assert isinstance(make_mask_source("gt"), GroundTruthMasks)
  s = make_mask_source("sam:vit_b:/nonexistent.pth")
  assert isinstance(s, SamMasks)
  with pytest.raises(ValueError, match="unknown mask source"):
    make_mask_source("magic")
