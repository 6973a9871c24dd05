"""Pose conversion, resize / crop with K, forward warping, covisibility (analytic scenes)."""

import numpy as np
import pytest

from geometry.forward_warp import forward_warp
from p3sim_jax.eval.image_io import resize_short_side_and_center_crop
from p3sim_jax.eval.poses import PoseError, check_se3, opengl_to_opencv
from p3sim_jax.eval.synthetic import covisibility

K = np.array([[10.0, 0, 9.5], [0, 10.0, 7.5], [0, 0, 1]])  # 20 x 16 image, centred


def test_opengl_to_opencv_by_hand():
  # A GL camera at the origin with identity rotation looks down -Z, y up. The world point
  # (0.3, -0.2, -2) is right of and below the optical axis, 2 in front.
  T = opengl_to_opencv(np.eye(4))
  Xc = np.linalg.inv(T) @ np.array([0.3, -0.2, -2.0, 1.0])
  np.testing.assert_allclose(Xc[:3], [0.3, 0.2, 2.0])  # OpenCV: x right, y down, z forward
  with pytest.raises(PoseError, match="orthonormal"):
    check_se3(np.diag([2.0, 1, 1, 1]), "p")
  with pytest.raises(PoseError, match="reflection"):
    check_se3(np.diag([-1.0, 1, 1, 1]), "p")


def test_resize_crop_keeps_projection():
  # A Gaussian blob drawn at a sub-pixel projection must land where the new K projects.
  H, W = 80, 120
  Kf = np.array([[100.0, 0, 59.5], [0, 100.0, 39.5], [0, 0, 1]])
  X = np.array([0.31, -0.12, 2.0])
  u, v = (Kf @ X / X[2])[:2]
  yy, xx = np.mgrid[0:H, 0:W]
  img = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 3.0**2))[..., None].repeat(3, -1).astype(np.float32)
  out, K2, _ = resize_short_side_and_center_crop(img, Kf, 40)
  assert out.shape == (40, 40, 3)
  u2, v2 = (K2 @ X / X[2])[:2]
  w = out[..., 0]
  cy, cx = (w * yy[:40, :40]).sum() / w.sum(), (w * xx[:40, :40]).sum() / w.sum()
  assert (cx, cy) == pytest.approx((u2, v2), abs=0.05)


def _translate(tx=0.0, ty=0.0, tz=0.0):
  T = np.eye(4)
  T[:3, 3] = [tx, ty, tz]
  return T


def test_warp_identity_reproduces_source():
  r = np.random.RandomState(0)
  img = r.uniform(0, 1, (16, 20, 3)).astype(np.float32)
  res = forward_warp(img, np.full((16, 20), 2.0, np.float32), K, np.eye(4)[None], np.eye(4))
  np.testing.assert_allclose(res.rgb, img, atol=1e-6)
  assert not res.holes.any()
  np.testing.assert_allclose(res.depth, 2.0, atol=1e-6)


def test_warp_plane_shifts_by_disparity_and_leaves_holes():
  r = np.random.RandomState(1)
  img = r.uniform(0, 1, (16, 20, 3)).astype(np.float32)
  # Camera moves right by 0.6 at depth 2 with f = 10: content moves 3 px left.
  res = forward_warp(img, np.full((16, 20), 2.0, np.float32), K, np.eye(4)[None], _translate(0.6))
  np.testing.assert_allclose(res.rgb[:, :17], img[:, 3:], atol=1e-5)
  assert res.holes[:, 17:].all() and not res.holes[:, :17].any()
  assert (res.rgb[:, 17:] == 0).all()
  filled = forward_warp(img, np.full((16, 20), 2.0, np.float32), K, np.eye(4)[None], _translate(0.6), fill="nearest")
  np.testing.assert_allclose(filled.rgb[:, 17:], np.repeat(img[:, 19:20], 3, axis=1), atol=1e-5)
  assert filled.holes[:, 17:].all()  # still reported as holes


def test_warp_zbuffer_keeps_the_nearer_surface():
  img = np.zeros((16, 20, 3), np.float32)
  img[:, :10] = [1, 0, 0]  # near, depth 1
  img[:, 10:] = [0, 0, 1]  # far, depth 4
  depth = np.where(np.arange(20) < 10, 1.0, 4.0)[None].repeat(16, 0).astype(np.float32)
  # Camera moves left by 0.4: near content moves 4 px right, far content 1 px right.
  res = forward_warp(img, depth, K, np.eye(4)[None], _translate(-0.4))
  assert np.allclose(res.rgb[:, 4:14], [1, 0, 0], atol=1e-6)  # near covers far at 11..13
  assert np.allclose(res.rgb[:, 14:], [0, 0, 1], atol=1e-6)
  assert res.holes[:, :4].all() and not res.holes[:, 4:].any()


def test_background_fill_copies_the_farther_side():
  img = np.zeros((16, 20, 3), np.float32)
  img[:, :10] = [1, 0, 0]  # near, depth 1
  img[:, 10:] = [0, 0, 1]  # far, depth 4
  depth = np.where(np.arange(20) < 10, 1.0, 4.0)[None].repeat(16, 0).astype(np.float32)
  # Camera moves right: near content moves 4 px left, far 1 px: a 3-px gap opens at the edge.
  res = forward_warp(img, depth, K, np.eye(4)[None], _translate(0.4), fill="background")
  assert res.holes[:, 6:9].all() and res.holes.sum() == 16 * (3 + 1)
  assert np.allclose(res.rgb[:, 6:9], [0, 0, 1])  # revealed background, not the near object
  assert np.allclose(res.rgb[:, 19], [0, 0, 1])  # border hole: the only side there is
  near = forward_warp(img, depth, K, np.eye(4)[None], _translate(0.4), fill="nearest")
  assert np.allclose(near.rgb[:, 6], [1, 0, 0])  # nearest-fill smears the occluder instead


def test_warp_moves_only_the_labelled_object():
  r = np.random.RandomState(2)
  img = r.uniform(0, 1, (16, 20, 3)).astype(np.float32)
  seg = np.zeros((16, 20), np.int32)
  seg[4:10, 5:10] = 7
  depth = np.full((16, 20), 2.0, np.float32)
  depth[seg == 7] = 1.5  # in front of the wall
  res = forward_warp(img, depth, K, np.eye(4)[None], np.eye(4), seg=seg, motions={0: np.eye(4), 7: _translate(0.3)})
  # Object moves 2 px right; the background stays; the uncovered strip is a hole.
  np.testing.assert_allclose(res.rgb[4:10, 7:12], img[4:10, 5:10], atol=1e-5)
  assert (res.seg[4:10, 7:12] == 7).all() and (res.seg[4:10, 5:7] == 0).all()
  assert res.holes[4:10, 5:7].all() and res.holes.sum() == 12
  np.testing.assert_allclose(res.rgb[:4], img[:4], atol=1e-6)


def test_covisibility_camera_translation():
  depth = np.full((16, 20), 2.0, np.float32)
  cov = covisibility(K, np.eye(4), depth, None, _translate(0.6), depth, None, None)
  # Target columns 17..19 see world points beyond the source's right edge.
  assert cov[:, :17].all() and not cov[:, 17:].any()


def test_covisibility_object_motion_reveals_background():
  src_depth = np.full((16, 20), 3.0, np.float32)
  src_seg = np.zeros((16, 20), np.int32)
  src_depth[4:10, 10:15] = 1.5
  src_seg[4:10, 10:15] = 1
  # Object moves +0.45 in x at depth 1.5 with f = 10: 3 px right.
  tgt_depth = np.full((16, 20), 3.0, np.float32)
  tgt_seg = np.zeros((16, 20), np.int32)
  tgt_depth[4:10, 13:18] = 1.5
  tgt_seg[4:10, 13:18] = 1
  motions = {0: np.eye(4), 1: _translate(0.45)}
  cov = covisibility(K, np.eye(4), src_depth, src_seg, np.eye(4), tgt_depth, tgt_seg, motions)
  expect = np.ones((16, 20), bool)
  expect[4:10, 10:13] = False  # background the object used to hide
  np.testing.assert_array_equal(cov, expect)
  # Unknown motion (label absent) is never counted covisible.
  cov2 = covisibility(K, np.eye(4), src_depth, src_seg, np.eye(4), tgt_depth, tgt_seg, {0: np.eye(4)})
  assert not cov2[4:10, 13:18].any()
