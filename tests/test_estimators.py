"""Estimators: geometric flow, DIS flow, depth normalisation, the NVS scale alignment, loaders."""

import dataclasses

import numpy as np
import pytest

from data_pipeline.clip_format import Clip
from data_pipeline.estimators import ClipEstimators, complete_clip
from data_pipeline.estimators.depth_normalization import (
  MAX_CONDITIONING_DISPARITY,
  conditioning_disparity,
  near_depth,
  normalize_clip,
)
from data_pipeline.estimators.geometric_flow import static_flow
from data_pipeline.estimators.scale_alignment import FlowPair, ScaleAlignmentError, align_scale
from tests.fixtures.convert import K_SRC, camera_poses, render
from tests.fixtures.estimators import save_tiny_depth_anything

H, W = 48, 72
POSES = camera_poses(4)
FRAMES = [render(T, K_SRC, H, W) for T in POSES]


def test_normalised_depth_gives_the_codec_disparity_with_max_0_6():
  from p3sim_jax.tokenizer.config import HLQConfig
  from p3sim_jax.tokenizer.modality import depth_to_disparity

  depth = np.stack([f[1] for f in FRAMES])
  depth[0, :3, :3] = 0  # no measurement stays none
  nd, poses, s = normalize_clip(depth, POSES)
  assert s == pytest.approx(near_depth(depth)) and nd[nd > 0].min() == pytest.approx(1.0)
  codec = np.asarray(depth_to_disparity(HLQConfig(modality="depth"), nd))
  assert codec.max() == pytest.approx(MAX_CONDITIONING_DISPARITY, rel=1e-6) and np.all(codec[0, :3, :3] == 0)
  np.testing.assert_allclose(codec, conditioning_disparity(depth), rtol=1e-5, atol=1e-7)
  # one unit for depth and translations: the images (flow) do not change
  f0, v0 = static_flow(depth[0], depth[1], K_SRC, POSES[0], POSES[1])
  f1, v1 = static_flow(nd[0], nd[1], K_SRC, poses[0], poses[1])
  np.testing.assert_array_equal(v0, v1)
  np.testing.assert_allclose(f0, f1, atol=1e-4)
  np.testing.assert_allclose(poses[:, :3, :3], POSES[:, :3, :3])


def test_static_flow_matches_the_scene_and_masks_occlusion():
  d0, d1 = FRAMES[0][1], FRAMES[1][1]
  flow, valid = static_flow(d0, d1, K_SRC, POSES[0], POSES[1])
  # independent check: the world point of each pixel, projected into camera 1 by hand
  cols, rows = np.meshgrid(np.arange(W), np.arange(H))
  X = (
    np.stack([(cols - K_SRC[0, 2]) / K_SRC[0, 0], (rows - K_SRC[1, 2]) / K_SRC[1, 1], np.ones((H, W))], -1)
    * d0[..., None]
  )
  Xw = X @ POSES[0][:3, :3].T + POSES[0][:3, 3]
  Xc = (Xw - POSES[1][:3, 3]) @ POSES[1][:3, :3]
  uv = Xc[..., :2] / Xc[..., 2:] * K_SRC.diagonal()[:2] + K_SRC[:2, 2]
  np.testing.assert_allclose(flow[valid], (uv - np.stack([cols, rows], -1))[valid], atol=1e-3)
  assert valid.mean() > 0.8
  inside = (uv[..., 0] > -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < H - 0.5)
  assert not np.any(valid & ~inside)
  # an occluder in frame 1 hides what lands behind it
  occluded = d1.copy()
  occluded[10:30, 20:40] *= 0.5
  _, v2 = static_flow(d0, occluded, K_SRC, POSES[0], POSES[1])
  land = np.rint(uv).astype(int)
  hits = inside & (land[..., 1] >= 10) & (land[..., 1] < 30) & (land[..., 0] >= 20) & (land[..., 0] < 40)
  assert hits.sum() > 100 and not np.any(v2 & hits) and np.all(v2[~hits] == valid[~hits])


def test_dis_flow_recovers_a_known_shift_and_distrusts_flat_regions():
  cv2 = pytest.importorskip("cv2")
  from data_pipeline.estimators.flow import DISFlow

  big = render(POSES[0], K_SRC * np.array([[2], [2], [1]]), 2 * H, 2 * W)[0]
  M = np.array([[1, 0, 2.0], [0, 1, -1.0]])  # content moves +2 px right, 1 px up
  moved = cv2.warpAffine(big, M, (2 * W, 2 * H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
  a, b = big.copy(), moved.copy()
  a[:, :30] = b[:, :30] = 0.5  # a flat strip
  flow, valid = DISFlow()(a, b)
  assert valid[:, 40:-10].mean() > 0.7 and valid[:, 5:25].mean() < 0.05
  epe = np.linalg.norm(flow - [2.0, -1.0], axis=-1)[valid]
  assert np.median(epe) < 0.2


def _pairs(source, targets, noise=0.0, outliers=0.0, seed=0):
  rng = np.random.default_rng(seed)
  pairs = []
  for t in targets:
    f, v = static_flow(FRAMES[source][1], FRAMES[t][1], K_SRC, POSES[source], POSES[t])
    f = f + noise * rng.normal(size=f.shape)
    bad = rng.random(v.shape) < outliers
    f[bad] += rng.normal(scale=20.0, size=f[bad].shape)
    pairs.append(FlowPair(POSES[t], f.astype(np.float32), v))
  return pairs


@pytest.mark.parametrize("true_scale", [0.05, 2.7, 40.0])
def test_scale_alignment_recovers_the_scene_scale(true_scale):
  est = FRAMES[0][1] / true_scale  # depth in an unknown unit
  fit = align_scale(est, K_SRC, POSES[0], _pairs(0, [1, 2], noise=0.3, outliers=0.1))
  assert fit.scale == pytest.approx(true_scale, rel=5e-3)
  assert fit.pixels > 2000 and fit.covisible_fraction > 0.7 and fit.residual_px < 2.0


def test_scale_alignment_with_dis_flow_on_images():
  pytest.importorskip("cv2")
  from data_pipeline.estimators.flow import DISFlow

  big = [render(T, K_SRC * np.array([[4], [4], [1]]), 4 * H, 4 * W) for T in POSES[:3]]
  K = K_SRC * np.array([[4], [4], [1]])
  dis = DISFlow()
  pairs = [FlowPair(POSES[t], *dis(big[0][0], big[t][0])) for t in (1, 2)]
  fit = align_scale(big[0][1] / 3.0, K, POSES[0], pairs)
  assert fit.scale == pytest.approx(3.0, rel=0.03)


def test_scale_alignment_refuses_what_it_cannot_determine():
  rot = POSES[0].copy()
  rot[:3, :3] = POSES[3][:3, :3]
  f, v = np.zeros((H, W, 2), np.float32), np.ones((H, W), bool)
  with pytest.raises(ScaleAlignmentError, match="pure rotation"):
    align_scale(FRAMES[0][1], K_SRC, POSES[0], [FlowPair(rot, f, v)])
  with pytest.raises(ScaleAlignmentError, match="no covisible"):
    align_scale(FRAMES[0][1], K_SRC, POSES[0], [FlowPair(POSES[1], f, np.zeros((H, W), bool))])
  with pytest.raises(ValueError, match="target_pose"):
    align_scale(FRAMES[0][1], K_SRC, POSES[0], [FlowPair(np.full((4, 4), np.nan), f, v)])


class _WrongScaleDepth:
  """A 'monocular' estimator that knows the shape but not the unit (a different one per frame)."""

  name, kind = "wrong_scale", "relative"

  def __call__(self, rgb):
    return np.stack([FRAMES[t][1] * (0.3 + 0.2 * t) for t in range(len(rgb))]).astype(np.float32)


def test_estimated_depth_is_aligned_to_the_poses_then_normalised():
  pytest.importorskip("cv2")
  from data_pipeline.estimators.flow import DISFlow

  clip = Clip(rgb=np.stack([f[0] for f in FRAMES]), K=K_SRC, poses=POSES.copy(), meta={"name": "c"})
  out = complete_clip(clip, ClipEstimators(depth=_WrongScaleDepth(), flow=DISFlow()))
  scales = np.array(out.meta["depth_alignment"]["scales"])
  np.testing.assert_allclose(scales, 1 / (0.3 + 0.2 * np.arange(4)), rtol=0.05)
  s = out.meta["depth_unit_scale"]
  truth = np.stack([f[1] for f in FRAMES])
  assert np.abs(out.depth * s - truth).mean() / truth.mean() < 0.05
  assert out.meta["flow_source"] == "geometric" and out.flow_valid.mean() > 0.7
  np.testing.assert_allclose(out.poses[:, :3, 3] * s, POSES[:, :3, 3], atol=1e-9)


def test_flow_from_the_estimator_when_there_is_no_depth():
  pytest.importorskip("cv2")
  clip = Clip(rgb=np.stack([f[0] for f in FRAMES]), K=K_SRC, poses=POSES.copy(), meta={"name": "c"})
  out = complete_clip(clip, ClipEstimators.from_specs(flow="dis:fast"))
  assert out.depth is None and out.meta["flow_source"] == "dis:fast" and out.flow.shape == (3, H, W, 2)
  with pytest.raises(ValueError, match="geometric flow needs depth"):
    complete_clip(clip, dataclasses.replace(ClipEstimators(), flow_source="geometric"))


def test_depth_anything_loads_a_local_model(tmp_path):
  pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  from data_pipeline.estimators.depth import make_depth_estimator

  for kind in ("metric", "relative"):
    save_tiny_depth_anything(str(tmp_path / kind), transformers, kind)
    est = make_depth_estimator(f"depth_anything:{tmp_path / kind}")
    rgb = np.stack([f[0] for f in FRAMES[:2]])
    depth = est(rgb)
    assert est.kind == kind and depth.shape == (2, H, W) and depth.dtype == np.float32
    assert np.all(np.isfinite(depth)) and np.all(depth >= 0) and (depth > 0).mean() > 0.5
    np.testing.assert_array_equal(depth, est(rgb))  # eval mode: deterministic
  with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
    make_depth_estimator(f"depth_anything:{tmp_path / 'absent'}")


def test_colmap_poses_for_a_clip_without_them():
  pytest.importorskip("pycolmap")
  from scipy.ndimage import gaussian_filter, map_coordinates

  from data_pipeline.estimators.poses import ColmapPoses

  rng = np.random.default_rng(0)
  tex = np.stack([gaussian_filter(rng.random((512, 512)), 2.0) for _ in range(3)], -1)
  tex = (tex - tex.min()) / np.ptp(tex)

  def speckled(X):  # SIFT needs blobs, not the sinusoids of the other tests
    uv = [(X[..., 1] + 4) / 8 * 511, (X[..., 0] + 4) / 8 * 511]
    return np.stack([map_coordinates(tex[..., c], uv, order=1, mode="reflect") for c in range(3)], -1)

  from tests.fixtures import convert as fx

  K, h, w = K_SRC * np.array([[3], [3], [1]]), 144, 216
  poses = camera_poses(5)
  old, fx.texture = fx.texture, speckled
  try:
    rgb = np.stack([render(T, K, h, w)[0] for T in poses]).astype(np.float32)
  finally:
    fx.texture = old
  clip = Clip(rgb=rgb, K=K, poses=None, meta={"name": "no_poses"})
  out = complete_clip(clip, ClipEstimators(poses=ColmapPoses(), normalize_depth=False))
  assert out.meta["pose_source"] == "colmap" and out.poses.shape == (5, 4, 4)
  rel = lambda P: np.linalg.inv(P[0]) @ P  # noqa: E731  (frame 0 as the world: COLMAP picks its own)
  a, b = rel(poses), rel(out.poses)
  s = np.linalg.norm(a[-1, :3, 3]) / np.linalg.norm(b[-1, :3, 3])  # and its own unit
  for x, y in zip(a, b):
    cos = np.clip((np.trace(x[:3, :3].T @ y[:3, :3]) - 1) / 2, -1, 1)
    assert np.degrees(np.arccos(cos)) < 0.5
    assert np.linalg.norm(x[:3, 3] - s * y[:3, 3]) < 0.03 * np.linalg.norm(a[-1, :3, 3])
  np.testing.assert_allclose(out.K, K, atol=1e-6)


def test_exported_flow_network_from_a_local_file(tmp_path):
  """A tiny RAFT-shaped network (random convs + a known global shift), exported with torch.export."""
  torch = pytest.importorskip("torch")
  pytest.importorskip("cv2")
  from data_pipeline.estimators.flow import make_flow_estimator

  class TinyFlow(torch.nn.Module):
    def __init__(self):
      super().__init__()
      self.enc = torch.nn.Conv2d(6, 8, 3, padding=1)
      self.head = torch.nn.Conv2d(8, 2, 3, padding=1)

    def forward(self, image1: torch.Tensor, image2: torch.Tensor) -> list[torch.Tensor]:
      x = torch.cat([image1, image2], 1) / 255.0
      residual = 1e-3 * self.head(torch.relu(self.enc(x)))
      # "forward" pair (first image brighter on the left half) gets +shift, the backward one -shift
      sign = torch.where(image1.mean(dim=(1, 2, 3)) >= image2.mean(dim=(1, 2, 3)), 1.0, -1.0)
      shift = torch.tensor([1.5, -0.5]).view(1, 2, 1, 1) * sign.view(-1, 1, 1, 1)
      return [residual, shift + residual]

  torch.manual_seed(0)
  path = str(tmp_path / "tiny_flow.pt2")
  b, h, w = (torch.export.Dim(n, min=1, max=256) for n in "bhw")
  shapes = {k: {0: b, 2: 8 * h, 3: 8 * w} for k in ("image1", "image2")}  # RAFT-style: sizes of 8
  example = (255 * torch.rand(2, 3, 48, 72), 255 * torch.rand(2, 3, 48, 72))
  torch.export.save(torch.export.export(TinyFlow().eval(), example, dynamic_shapes=shapes), path)
  est = make_flow_estimator(f"torch:{path}")
  a = FRAMES[0][0][:45, :70]  # not a multiple of 8: padded inside
  flow, valid = est(a, a * 0.9)
  assert flow.shape == (45, 70, 2) and valid.shape == (45, 70)
  assert valid.mean() > 0.8  # +shift and -shift agree forward-backward
  np.testing.assert_allclose(flow[valid], np.broadcast_to([1.5, -0.5], flow[valid].shape), atol=0.02)
  assert not valid[:, -1].any()  # +1.5 px lands outside the last column
  with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
    make_flow_estimator(f"torch:{tmp_path / 'absent.pt2'}")
