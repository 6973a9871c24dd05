"""Converters on tiny fixtures in each public layout: axes, K after crop, depth units, geometric flow.

Every fixture renders one analytic scene; a converted clip must look like that scene
rendered at the clip's own K and poses (so a wrong axis, transpose or half pixel fails).
"""

import dataclasses
import json
import os

import numpy as np
import pytest

from data_pipeline.clip_format import list_clips, load_clip
from data_pipeline.convert import ClipEstimators, ConvertConfig, convert
from tests.fixtures.convert import (
  camera_poses,
  render,
  render_error,
  write_co3d,
  write_image_folder,
  write_nerfstudio,
  write_re10k,
  write_video,
)

SIZE = 32
CFG = ConvertConfig(size=SIZE, frames_per_clip=3)

cv2 = pytest.importorskip("cv2")

SOURCES = {
  "re10k": (lambda d: (write_re10k(d), d)[1], 0.005),
  "co3d": (lambda d: write_co3d(d), 0.025),  # JPEG frames
  "nerfstudio": (lambda d: (write_nerfstudio(os.path.join(d, "scene_1")), d)[1], 0.005),
  "video": (lambda d: write_image_folder(os.path.join(d, "capture")), 0.005),
  "video_file": (lambda d: write_video(os.path.join(d, "walk.avi")), 0.025),  # MJPG
}


@pytest.fixture(scope="module", params=sorted(SOURCES))
def converted(request, tmp_path_factory):
  name = request.param
  root = str(tmp_path_factory.mktemp(name))
  src = SOURCES[name][0](os.path.join(root, "src"))
  out = os.path.join(root, "clips")
  fmt = "video" if name.startswith("video") else name
  summary = convert(fmt, src, out, CFG, ClipEstimators())
  return name, out, summary, [load_clip(p) for p in list_clips(out)]


def test_converted_clips_match_the_scene_at_their_cameras(converted):
  name, out, summary, clips = converted
  assert summary.clips == 2 and summary.frames == 6 and not summary.bad
  assert [c.name for c in clips] == sorted(c.name for c in clips) and len(clips) == 2
  truth = camera_poses(6)
  for k, clip in enumerate(clips):
    assert clip.rgb.shape == (3, SIZE, SIZE, 3) and clip.meta["source"] == "real"
    s = clip.meta.get("depth_unit_scale", 1.0)
    assert render_error(clip, s) < SOURCES[name][1]
    want = truth[3 * k : 3 * k + 3].copy()
    got = clip.poses.copy()
    got[:, :3, 3] *= s
    np.testing.assert_allclose(got, want, atol=1e-5)
  # the check is sharp: one pixel of principal point off fails it
  shifted = dataclasses.replace(clips[0], K=clips[0].K + np.array([[0, 0, 1.0], [0, 0, 0], [0, 0, 0]]))
  assert render_error(shifted, shifted.meta.get("depth_unit_scale", 1.0)) > 2 * SOURCES[name][1]


def test_depth_is_normalised_and_flow_is_geometric(converted):
  name, _, _, clips = converted
  for clip in clips:
    if name not in ("co3d", "nerfstudio"):
      assert clip.depth is None and clip.flow is None  # nothing to compute them from
      continue
    s = clip.meta["depth_unit_scale"]
    valid = clip.depth > 0
    assert clip.depth[valid].min() == pytest.approx(1.0)  # nearest surface at 1: disparity max 0.6
    T = clip.poses[0].copy()
    T[:3, 3] *= s
    _, z = render(T, clip.K, SIZE, SIZE)
    assert np.abs(clip.depth[0] * s - z).mean() / z.mean() < 0.01  # metric units come back
    assert clip.meta["flow_source"] == "geometric" and clip.flow_valid.mean() > 0.8
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    for t in range(clip.num_frames - 1):
      f, v = clip.flow[t], clip.flow_valid[t]
      warped = cv2.remap(clip.rgb[t + 1], xx + f[..., 0], yy + f[..., 1], cv2.INTER_LINEAR)
      assert np.abs(warped - clip.rgb[t])[v].mean() < 0.03 < np.abs(clip.rgb[t + 1] - clip.rgb[t])[v].mean()
      assert np.all(f[~v] == 0)


def test_co3d_mask_becomes_label_one(converted):
  name, _, _, clips = converted
  if name != "co3d":
    pytest.skip("CO3D only")
  seg = clips[0].seg
  assert seg.dtype == np.int32 and set(np.unique(seg)) == {0, 1}


def test_rerun_skips_finished_sequences(converted):
  name, out, _, _ = converted
  fmt = "video" if name.startswith("video") else name
  src = os.path.join(os.path.dirname(out), "src")
  if name == "video_file":
    src = os.path.join(src, "walk.avi")
  mtimes = {p: os.path.getmtime(os.path.join(p, "meta.json")) for p in list_clips(out)}
  again = convert(fmt, src, out, CFG, ClipEstimators())
  assert again.skipped_done == again.sequences == 1 and again.clips == 0
  assert {p: os.path.getmtime(os.path.join(p, "meta.json")) for p in list_clips(out)} == mtimes
  with open(os.path.join(out, "convert_summary.json")) as f:
    assert json.load(f)["skipped_done"] == 1


def test_frame_stride_and_whole_sequence_clips(tmp_path):
  src = write_image_folder(str(tmp_path / "src" / "cap"))
  s = convert("video", src, str(tmp_path / "a"), ConvertConfig(size=SIZE, frames_per_clip=0, frame_stride=2))
  (clip,) = [load_clip(p) for p in list_clips(str(tmp_path / "a"))]
  assert s.clips == 1 and clip.meta["source_frames"] == [0, 2, 4]
  np.testing.assert_allclose(clip.poses, camera_poses(6)[[0, 2, 4]], atol=1e-6)


def test_nerfstudio_distortion_is_removed(tmp_path):
  """Frames written through an OpenCV-distorted camera come out as the pinhole scene."""
  scene = write_nerfstudio(str(tmp_path / "scene"), depth=False)
  dist = {"k1": -0.3, "k2": 0.05, "p1": 0.002, "p2": -0.002}
  from tests.fixtures.convert import K_SRC

  with open(os.path.join(scene, "transforms.json")) as f:
    meta = json.load(f)
  for fr in meta["frames"]:  # re-render each frame through the distortion (inverse map)
    p = os.path.join(scene, fr["file_path"])
    img = cv2.imread(p)[..., ::-1].astype(np.float32) / 255
    h, w = img.shape[:2]
    pts = np.stack(np.meshgrid(np.arange(w), np.arange(h)), -1).reshape(-1, 1, 2).astype(np.float64)
    d = np.array([dist["k1"], dist["k2"], dist["p1"], dist["p2"], 0.0])
    und = cv2.undistortPoints(pts, K_SRC, d, P=K_SRC).reshape(h, w, 2).astype(np.float32)
    warped = cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    cv2.imwrite(p, np.round(warped[..., ::-1] * 255).astype(np.uint8))
  plain = render_error_of(str(tmp_path / "plain"), scene, {})
  meta.update(dist)
  with open(os.path.join(scene, "transforms.json"), "w") as f:
    json.dump(meta, f)
  fixed = render_error_of(str(tmp_path / "fixed"), scene, dist)
  assert fixed < 0.01 < 0.03 < plain


def render_error_of(out, scene, dist):
  convert("nerfstudio", scene, out, ConvertConfig(size=SIZE, frames_per_clip=3))
  return float(np.mean([render_error(load_clip(p)) for p in list_clips(out)]))


def test_cli_converts_and_reports(tmp_path):
  import subprocess
  import sys

  scene = write_nerfstudio(str(tmp_path / "src" / "room"))
  repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  cmd = [sys.executable, "-m", "experiments.convert", "--format", "nerfstudio", os.path.dirname(scene)]
  cmd += ["--out", str(tmp_path / "clips"), "--config.size=32", "--config.frames_per_clip=3", "--config.flow=none"]
  p = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-2000:]
  d = json.loads(p.stdout.strip().splitlines()[-1])
  assert d["clips"] == 2 and d["bad_count"] == 0 and d["format"] == "nerfstudio"
  clip = load_clip(list_clips(str(tmp_path / "clips"))[0])
  assert clip.meta["flow_source"] == "geometric" and clip.meta["dataset"] == "nerfstudio"
