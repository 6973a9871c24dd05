"""The validity contract (docs/validity.md): each rule at each entry point, named errors for
damaged codec directories and degenerate calls, and Gamma's numerics far from the origin."""

import json
import os

import numpy as np
import pytest

from data_pipeline import clip_format
from data_pipeline.random_clips import random_clip
from geometry import GeometrizerConfig, SceneMemory, geometrize
from geometry import groundtruth as G
from p3sim_jax.simulator import check_frame
from p3sim_jax.tokenizer import Codec, CodecError, load_codec, save_codec
from tests.fixtures.tiny_codec import numpy_params, tiny

S = 16
K = np.array([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]])
POSE = np.eye(4)


def _frame(rgb=None, depth=None, k=None, pose=None):
  rgb = np.full((S, S, 3), 0.5, np.float32) if rgb is None else rgb
  depth = np.full((S, S), 2.0, np.float32) if depth is None else depth
  return rgb, depth, K if k is None else k, POSE if pose is None else pose


def _clip_entry(rgb, depth, k, pose):
  """clip_format.validate (what save_clip and load_clip run) on a 2-frame clip of this frame."""
  clip = clip_format.Clip(
    rgb=np.stack([rgb, rgb]), K=k, poses=np.stack([pose, pose]), depth=np.stack([depth, depth]), meta={"name": "c"}
  )
  clip_format.validate(clip)


def _frame_entry(rgb, depth, k, pose):
  check_frame(rgb, depth, k, pose)


def _gamma_entry(rgb, depth, k, pose):
  geometrize(depth, k, pose, pose)


def _memory_entry(rgb, depth, k, pose):
  SceneMemory().integrate(depth, k, pose)


ALL = {"clip": _clip_entry, "frame": _frame_entry, "gamma": _gamma_entry, "memory": _memory_entry}
flipped = K.copy()
flipped[0, 0] = -16.0
skewed = K.copy()
skewed[0, 1] = 0.5
reflection = np.diag([1.0, 1.0, -1.0, 1.0])
RULES = {
  "negative depth": (dict(depth=np.full((S, S), -1.0, np.float32)), "negative"),
  "-inf depth": (dict(depth=np.full((S, S), -np.inf, np.float32)), "negative"),
  "integer depth": (dict(depth=np.full((S, S), 2, np.int32)), "float"),
  "negative focal length": (dict(k=flipped), "focal"),
  "skewed K": (dict(k=skewed), "skew"),
  "non-finite K": (dict(k=K * np.nan), "non-finite"),
  "reflected pose": (dict(pose=reflection), "SE\\(3\\)"),
}
RGB_RULES = {
  "rgb above 1": (dict(rgb=np.full((S, S, 3), 1.5, np.float32)), "\\[0, 1\\]"),
  "rgb below 0": (dict(rgb=np.full((S, S, 3), -0.1, np.float32)), "\\[0, 1\\]"),
  "NaN rgb": (dict(rgb=np.full((S, S, 3), np.nan, np.float32)), "NaN"),
  "uint8 rgb": (dict(rgb=np.full((S, S, 3), 128, np.uint8)), "float"),
}


@pytest.mark.parametrize("entry", list(ALL))
@pytest.mark.parametrize("rule", list(RULES))
def test_each_rule_is_enforced_at_each_entry_point(entry, rule):
  change, match = RULES[rule]
  with pytest.raises(ValueError, match=match):
    ALL[entry](*_frame(**change))


@pytest.mark.parametrize("entry", ["clip", "frame"])
@pytest.mark.parametrize("rule", list(RGB_RULES))
def test_rgb_rules_at_the_entry_points_that_take_images(entry, rule):
  change, match = RGB_RULES[rule]
  with pytest.raises(ValueError, match=match):
    ALL[entry](*_frame(**change))


@pytest.mark.parametrize("entry", ["clip", "frame", "gamma"])
def test_nan_and_inf_depth_mean_no_measurement_everywhere(entry):
  depth = np.full((S, S), 2.0, np.float32)
  depth[:4] = np.nan
  depth[4:8] = np.inf
  depth[8:10] = 0.0
  ALL[entry](*_frame(depth=depth))  # accepted
  if entry == "frame":
    f = check_frame(*_frame(depth=depth))
    assert not f.depth[:10].any() and (f.depth[10:] == 2.0).all()


@pytest.fixture(scope="module")
def codecs():
  return {m: Codec(tiny(m), numpy_params(tiny(m))) for m in ("rgb", "depth")}


def test_codec_encode_holds_to_the_contract(codecs):
  # (the checks run before the jitted encoder: nothing compiles here)
  for bad, match in ((1.5, "\\[0, 1\\]"), (-0.1, "\\[0, 1\\]"), (np.nan, "NaN")):
    with pytest.raises(CodecError, match=match):
      codecs["rgb"].encode(np.full((1, 16, 16, 3), bad, np.float32))
  with pytest.raises(CodecError, match="empty batch"):
    codecs["rgb"].encode(np.zeros((0, 16, 16, 3), np.float32))
  for bad in (-2.0, -np.inf):
    with pytest.raises(CodecError, match="negative"):
      codecs["depth"].encode(np.full((1, 16, 16, 1), bad, np.float32))


def test_clip_loader_checks_flow_where_valid_and_frames_against_meta(tmp_path):
  path = str(tmp_path / "clip")
  clip_format.save_clip(random_clip(0, size=S, frames=3), path)
  flow = np.load(os.path.join(path, "flow.npy"))
  valid = np.load(os.path.join(path, "flow_valid.npy"))
  flow[~valid] = np.nan  # where the mask says invalid: fine
  np.save(os.path.join(path, "flow.npy"), flow)
  clip_format.load_clip(path)
  flow[valid] = np.inf
  np.save(os.path.join(path, "flow.npy"), flow)
  with pytest.raises(clip_format.ClipFormatError, match="'flow'.*non-finite"):
    clip_format.load_clip(path)
  clip_format.save_clip(random_clip(0, size=S, frames=3), path)
  meta = json.load(open(os.path.join(path, "meta.json")))
  json.dump(dict(meta, frames=99), open(os.path.join(path, "meta.json"), "w"))
  with pytest.raises(clip_format.ClipFormatError, match="frames=99, rgb.npy has 3"):
    clip_format.load_clip(path)
  json.dump([meta], open(os.path.join(path, "meta.json"), "w"))
  with pytest.raises(clip_format.ClipFormatError, match="JSON object"):
    clip_format.load_clip(path)


def test_damaged_codec_directory_is_a_codec_error_naming_the_file(tmp_path, codecs):
  path = str(tmp_path / "codec")
  save_codec(path, codecs["rgb"].config, codecs["rgb"].params)
  meta = os.path.join(path, "codec.json")
  good = open(meta).read()
  for content in ("{not json", "[1, 2]", json.dumps(dict(json.loads(good), config="rgb"))):
    open(meta, "w").write(content)
    with pytest.raises(CodecError, match="codec.json|bad config"):
      load_codec(path)
  open(meta, "w").write(good)
  params = os.path.join(path, "params.npz")
  data = open(params, "rb").read()
  open(params, "wb").write(data[: len(data) // 2])
  with pytest.raises(CodecError, match="params.npz.*corrupt"):
    load_codec(path)


def test_degenerate_geometry_calls_are_named_errors():
  rgb, depth, k, pose = _frame()
  with pytest.raises(ValueError, match="GeometrizerConfig"):
    geometrize(depth, k, pose, pose, config={"epsilon": 0.1})
  memory = SceneMemory()
  memory.integrate(depth, k, pose)
  with pytest.raises(ValueError, match="shape must be at least 2x2"):
    memory.geometrize(pose, shape=(0, 0))
  with pytest.raises(ValueError, match="shape must be"):
    memory.geometrize(pose, shape=(4,))
  huge = k.copy()
  huge[0, 0] = 1e300  # finite, but the flow overflows: an error, not infinite flow marked valid
  target = np.eye(4)
  target[0, 3] = 0.5
  with pytest.raises(ValueError, match="non-finite"):
    geometrize(depth, huge, pose, target)
  assert GeometrizerConfig() == GeometrizerConfig()


def test_poses_far_from_the_origin_give_the_same_conditioning():
  world = G.toy_world()
  k = G.intrinsics(48)
  pose = G.look_at([0.3, -4.0, 2.0], [0.0, 0.3, 0.4])
  target = G.look_at([0.9, -3.6, 2.2], [0.0, 0.3, 0.4])
  gt = G.GroundTruth.build(world, world, k, pose, pose, (48, 48))
  depth, seg = gt.source_depth, np.maximum(gt.source_seg, 0)
  near = geometrize(depth, k, pose, target, seg)
  shift = np.eye(4)
  shift[:3, 3] = [1e6, -1e6, 1e6]
  far = geometrize(depth, k, shift @ pose, shift @ target, seg)
  assert near.depth_valid.sum() > 1000
  np.testing.assert_array_equal(far.depth_valid, near.depth_valid)
  np.testing.assert_allclose(far.depth, near.depth, atol=1e-4)
  np.testing.assert_array_equal(far.flow_valid, near.flow_valid)
  np.testing.assert_allclose(far.flow, near.flow, atol=1e-3)
