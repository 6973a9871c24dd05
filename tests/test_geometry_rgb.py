"""Sparse target RGB (geometrize(..., rgb=...), SceneMemory.integrate(..., rgb=...)) against
the synthetic world's truly rendered target images, and its patch mask, input checks and the
rgb=None path (bit-identical to the call without it)."""

import dataclasses

import numpy as np
import pytest

from data_pipeline.synthetic import SyntheticConfig, sample_scene
from data_pipeline.synthetic.render import SceneRenderer
from geometry import SceneMemory, geometrize
from geometry import groundtruth as G
from geometry.conditioning import HIT_SURFACE, Conditioning

SIZE, SEEDS, T1 = 64, (0, 2, 3), 4  # camera trajectories: static, mixed, pan
FIELDS = ("flow", "flow_valid", "depth", "depth_valid", "hit_kind", "hit_label")


def _render(scene, objects_t: int, camera_pose) -> np.ndarray:
  """The true image with the objects as at frame objects_t, seen from camera_pose."""
  poses = np.array(scene.camera_poses)
  poses[objects_t] = camera_pose
  rgb, _, _ = SceneRenderer(dataclasses.replace(scene, camera_poses=poses)).render(objects_t)
  return rgb


def _psnr(a, b):
  return float(10 * np.log10(1.0 / max(np.mean((a - b) ** 2), 1e-12)))


@pytest.fixture(scope="module")
def results():
  out = {case: [] for case in G.CASES}
  for seed in SEEDS:
    scene = sample_scene(seed, SyntheticConfig(size=SIZE, frames=T1 + 1))
    source_rgb, _, _ = SceneRenderer(scene).render(0)
    for case in G.CASES:
      s = G.scenario(scene, case, 0, T1)
      cond = geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions, rgb=source_rgb)
      plain = geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions)
      # The truth: static keeps the objects at t0, object keeps the camera at t0.
      true = _render(scene, 0 if case == "static" else T1, s.target_pose)
      out[case].append(dict(s=s, cond=cond, plain=plain, true=true, source=source_rgb))
  return out


@pytest.mark.parametrize("case", G.CASES)
def test_rgb_matches_the_truly_rendered_target(results, case):
  for r in results[case]:
    cond, s, true = r["cond"], r["s"], r["true"]
    v = cond.rgb_valid
    assert cond.rgb.dtype == np.float32 and cond.rgb.shape == (SIZE, SIZE, 3)
    assert not (v & ~cond.depth_valid).any()  # a subset of the sparse depth
    assert np.all(cond.rgb[~v] == 0)
    assert v.sum() >= 0.99 * cond.depth_valid.sum()  # colour wherever the depth is
    assert v.mean() > 0.3
    ok = v & s.gt.covisible
    err = np.abs(cond.rgb - true)[ok]
    assert np.median(err) <= 0.015, np.median(err)
    assert _psnr(cond.rgb[ok], true[ok]) >= 27.0
    # Where the camera moved the source image itself is far off: the warp is what fits.
    unwarped = _psnr(r["source"][ok], true[ok])
    if unwarped < 25:
      assert _psnr(cond.rgb[ok], true[ok]) >= unwarped + 5


@pytest.mark.parametrize("case", G.CASES)
def test_rgb_is_never_on_unknown_motion_or_unseen_space(results, case):
  for r in results[case]:
    cond, s = r["cond"], r["s"]
    v = cond.rgb_valid
    assert np.all(cond.hit_kind[v] == HIT_SURFACE)  # not an undersurface, not an unknown object
    if s.motions is not None:
      assert not np.isin(cond.hit_label[v], [l for l in np.unique(s.seg) if l not in s.motions]).any()
    # Against the truth: what the target sees there was seen by the source (the rare misses
    # are an unknown-motion object that moved in front, which nothing can know, and edges).
    assert np.sum(v & s.gt.covisible) >= 0.97 * v.sum()


def test_rgb_none_is_bit_identical_and_has_no_rgb(results):
  for case in G.CASES:
    for r in results[case]:
      assert r["plain"].rgb is None and r["plain"].rgb_valid is None
      for name in FIELDS:
        np.testing.assert_array_equal(getattr(r["cond"], name), getattr(r["plain"], name), err_msg=name)
  s = results["joint"][0]["s"]
  explicit = geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions, rgb=None)
  for name in FIELDS:
    np.testing.assert_array_equal(getattr(explicit, name), getattr(results["joint"][0]["plain"], name))
  assert explicit.rgb is None and explicit.rgb_valid is None


def test_identity_view_returns_the_source_colours():
  world = G.toy_world()
  K, pose = G.intrinsics(48), G.look_at([0.3, -4.0, 2.0], [0.0, 0.3, 0.4])
  gt = G.GroundTruth.build(world, world, K, pose, pose, (48, 48))
  rgb = np.random.default_rng(0).uniform(size=(48, 48, 3)).astype(np.float32)
  c = geometrize(gt.source_depth, K, pose, pose, np.maximum(gt.source_seg, 0), rgb=rgb)
  np.testing.assert_array_equal(c.rgb_valid, c.depth_valid)
  assert np.abs(c.rgb - rgb)[c.rgb_valid].max() < 1e-4


# ------------------------------------------------------------------ patch mask
def _flat_conditioning(depth, rgb_valid):
  h, w = depth.shape
  valid = np.ones((h, w), bool)
  return Conditioning(
    np.zeros((h, w, 2), np.float32),
    valid,
    depth.astype(np.float32),
    valid,
    np.full((h, w), HIT_SURFACE, np.int8),
    np.zeros((h, w), np.int64),
    np.zeros((h, w, 3), np.float32),
    rgb_valid,
  )


def test_patch_valid_rgb_rejects_invalid_pixels_and_depth_edges():
  depth = np.full((16, 16), 2.0) * (1 + 0.01 * np.arange(16))[None, :]  # a 1 % per pixel slope
  c = _flat_conditioning(depth, np.ones((16, 16), bool))
  assert c.patch_valid(8, "rgb").all()
  c.rgb_valid[3, 3] = False  # one invalid pixel
  np.testing.assert_array_equal(c.patch_valid(8, "rgb"), [[False, True], [True, True]])
  c.rgb_valid[3, 3] = True
  c.depth[10, 4] *= 1.2  # a depth discontinuity inside the lower left patch
  np.testing.assert_array_equal(c.patch_valid(8, "rgb"), [[True, True], [False, True]])
  assert c.patch_valid(8, "rgb", max_depth_jump=0.3).all()
  assert c.patch_valid(8, "depth").all()  # the depth mask does not look at jumps
  # A jump exactly on a patch border is not inside any patch.
  edge = _flat_conditioning(np.where(np.arange(16)[None, :] < 8, 2.0, 3.0) * np.ones((16, 1)), np.ones((16, 16), bool))
  assert edge.patch_valid(8, "rgb").all()
  assert not edge.patch_valid(16, "rgb").any()
  with pytest.raises(ValueError, match="max_depth_jump"):
    c.patch_valid(8, "rgb", max_depth_jump=-1.0)
  with pytest.raises(ValueError, match="which"):
    c.patch_valid(8, "colour")


def test_patch_valid_rgb_is_a_subset_of_depth_and_needs_rgb(results):
  for case in G.CASES:
    for r in results[case]:
      cond = r["cond"]
      rgb_patches, depth_patches = cond.patch_valid(8, "rgb"), cond.patch_valid(8)
      assert not (rgb_patches & ~depth_patches).any()
      assert rgb_patches.shape == (SIZE // 8, SIZE // 8)
  cond = results["static"][0]["cond"]
  assert cond.patch_valid(8, "rgb").any()
  # Patches straddling an object's outline hold a depth edge: fewer than the depth patches.
  assert sum(r["cond"].patch_valid(4, "rgb").sum() for r in results["joint"]) < sum(
    r["cond"].patch_valid(4).sum() for r in results["joint"]
  )
  with pytest.raises(ValueError, match="no rgb"):
    results["static"][0]["plain"].patch_valid(8, "rgb")


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
  "bad, match",
  [
    (lambda rgb: rgb[:-1], r"rgb must be \(H, W, 3\)"),
    (lambda rgb: rgb[..., :2], r"rgb must be \(H, W, 3\)"),
    (lambda rgb: (rgb * 255).astype(np.uint8), "rgb must be float"),
    (lambda rgb: np.where(np.arange(SIZE)[:, None, None] == 3, np.nan, rgb), "rgb has NaN"),
    (lambda rgb: rgb * 2.0 + 0.5, r"rgb must lie in \[0, 1\]"),
  ],
)
def test_bad_rgb_raises_naming_it(results, bad, match):
  r = results["static"][0]
  s = r["s"]
  with pytest.raises(ValueError, match=match):
    geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, rgb=bad(r["source"]))
  memory = SceneMemory(resolution=16)
  with pytest.raises(ValueError, match=match):
    memory.integrate(s.depth, s.K, s.pose, s.seg, rgb=bad(r["source"]))
  assert memory.frames == 0  # nothing was integrated


# ------------------------------------------------------------------ the memory
@pytest.fixture(scope="module")
def orbit():
  cfg = SyntheticConfig(size=SIZE, frames=9, trajectory_probs=(0, 0, 0, 1.0, 0), static_object_prob=1.0)
  scene = sample_scene(7, cfg)
  renderer = SceneRenderer(scene)
  return scene, {t: renderer.render(t) for t in (0, 1, 2, 4)}


def test_memory_colours_surfaces_seen_only_by_an_earlier_frame(orbit):
  scene, frames = orbit
  memory, plain = SceneMemory(resolution=64), SceneMemory(resolution=64)
  for t in (0, 4):
    rgb, depth, seg = frames[t]
    memory.integrate(depth, scene.K, scene.camera_poses[t], seg, rgb=rgb)
    plain.integrate(depth, scene.K, scene.camera_poses[t], seg)
  rgb4, depth4, seg4 = frames[4]
  for t in (1, 2):
    target = scene.camera_poses[t]
    cond, base = memory.geometrize(target), plain.geometrize(target)
    for name in FIELDS:  # rgb changes nothing else
      np.testing.assert_array_equal(getattr(cond, name), getattr(base, name), err_msg=name)
    assert base.rgb is None and base.rgb_valid is None
    one = geometrize(depth4, scene.K, scene.camera_poses[4], target, seg4, rgb=rgb4)
    v = cond.rgb_valid
    assert not (v & ~cond.depth_valid).any() and v.sum() >= 0.99 * cond.depth_valid.sum()
    older = v & ~one.rgb_valid  # only frame 0 saw these
    assert older.sum() > 50
    true = frames[t][0]
    assert _psnr(cond.rgb[older], true[older]) >= 27.0
    assert np.median(np.abs(cond.rgb - true)[older]) <= 0.015
    assert _psnr(cond.rgb[v], true[v]) >= 27.0


def test_memory_prefers_the_latest_frame_and_forgets_unknown_objects(orbit):
  scene, frames = orbit
  (_, d0, s0), (_, d1, s1) = frames[0], frames[2]
  first, second = np.full(d0.shape + (3,), 0.25, np.float32), np.full(d0.shape + (3,), 0.75, np.float32)
  target = scene.camera_poses[1]
  memory = SceneMemory(resolution=64)
  memory.integrate(d0, scene.K, scene.camera_poses[0], s0, rgb=first)
  memory.integrate(d1, scene.K, scene.camera_poses[2], s1, rgb=second)
  cond = memory.geometrize(target)
  one = geometrize(d1, scene.K, scene.camera_poses[2], target, s1, rgb=second)
  v = cond.rgb_valid
  colour = cond.rgb[..., 0]
  assert np.allclose(cond.rgb[v], cond.rgb[v][:, :1], atol=1e-6)  # grey: no blends of channels
  assert np.all(np.isclose(colour[v], 0.25, atol=1e-5) | np.isclose(colour[v], 0.75, atol=1e-5))
  both = v & one.rgb_valid  # the last frame sees them: its colour
  assert both.sum() > 1000 and np.all(np.isclose(colour[both], 0.75, atol=1e-5))
  assert (np.isclose(colour, 0.25, atol=1e-5) & v).sum() > 20  # the rest from frame 0
  # An object whose motion is unknown when the second frame arrives is forgotten: no colour
  # of it from the first frame.
  label = next(int(l) for l in scene.labels if (s0 == l).sum() > 30 and (s1 == l).sum() > 30)
  forgetful = SceneMemory(resolution=64)
  forgetful.integrate(d0, scene.K, scene.camera_poses[0], s0, rgb=first)
  motions = {int(l): np.eye(4) for l in [0, *scene.labels] if int(l) != label}
  forgetful.integrate(d1, scene.K, scene.camera_poses[2], s1, motions, rgb=second)
  cond = forgetful.geometrize(target)
  mine = cond.rgb_valid & (cond.hit_label == label)
  assert mine.any() and np.all(np.isclose(cond.rgb[mine][:, 0], 0.75, atol=1e-5))
  # A frame integrated without rgb adds no colour but keeps the earlier frames'.
  mixed = SceneMemory(resolution=64)
  mixed.integrate(d0, scene.K, scene.camera_poses[0], s0, rgb=first)
  mixed.integrate(d1, scene.K, scene.camera_poses[2], s1)
  cond = mixed.geometrize(target)
  assert cond.rgb_valid.any() and np.allclose(cond.rgb[cond.rgb_valid], 0.25, atol=1e-5)


@pytest.mark.parametrize("shape", [(9, 7), (5, 2), (2, 6)])
def test_triangle_labels_are_the_kept_triangles(shape):
  from geometry.camera import backproject
  from geometry.colour import triangle_labels
  from geometry.surface import _cell_triangle_keep, surface_meshes

  rng = np.random.default_rng(1)
  h, w = shape
  depth = rng.uniform(2.0, 2.2, shape)
  depth[rng.uniform(size=shape) < 0.15] = 0.0
  seg = rng.integers(0, 3, shape) * (rng.uniform(size=shape) < 0.3)
  K, pose = G.intrinsics(max(shape)), np.eye(4)
  points, valid = backproject(depth, K, pose), depth > 0
  table = triangle_labels(surface_meshes(points, valid, seg, pose[:3, 3]), shape)
  (k1, _), (k2, _) = _cell_triangle_keep(points, valid, seg, pose[:3, 3], np.cos(np.deg2rad(80.0)))
  none = np.iinfo(table.dtype).min
  np.testing.assert_array_equal(table[0] != none, k1)
  np.testing.assert_array_equal(table[1] != none, k2)
  np.testing.assert_array_equal(table[0][k1], seg[:-1, :-1][k1])  # T1's pixel a
  np.testing.assert_array_equal(table[1][k2], seg[:-1, 1:][k2])  # T2's pixel b
