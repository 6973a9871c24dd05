"""Gamma (geometry.geometrize): API, invariants and bad input, on a small ray-cast toy world."""

import numpy as np
import pytest
import trimesh.transformations as tf

from geometry import GeometrizerConfig, geometrize
from geometry import groundtruth as G
from geometry.conditioning import HIT_UNKNOWN_SURFACE

SIZE = 48


@pytest.fixture(scope="module")
def toy():
  world = G.toy_world()
  K = G.intrinsics(SIZE)
  pose = G.look_at([0.3, -4.0, 2.0], [0.0, 0.3, 0.4])
  gt = G.GroundTruth.build(world, world, K, pose, pose, (SIZE, SIZE))
  return dict(world=world, K=K, pose=pose, depth=gt.source_depth, seg=np.maximum(gt.source_seg, 0))


def test_identity_view_reproduces_depth_and_zero_flow(toy):
  c = geometrize(toy["depth"], toy["K"], toy["pose"], toy["pose"], toy["seg"])
  assert c.depth_valid.mean() > 0.85  # misses: label borders, grazing triangles
  rel = np.abs(c.depth - toy["depth"])[c.depth_valid] / toy["depth"][c.depth_valid]
  assert rel.max() < 1e-4
  assert c.flow_valid.all() and np.abs(c.flow).max() < 1e-6
  assert c.flow.dtype == np.float32 and c.depth.dtype == np.float32 and c.flow.shape == (SIZE, SIZE, 2)
  assert np.all(c.depth[~c.depth_valid] == 0)


def test_static_motions_none_equals_all_identity(toy):
  target = G.look_at([0.9, -3.6, 2.2], [0.0, 0.3, 0.4])
  a = geometrize(toy["depth"], toy["K"], toy["pose"], target, toy["seg"])
  b = geometrize(toy["depth"], toy["K"], toy["pose"], target, toy["seg"], motions={k: np.eye(4) for k in range(4)})
  np.testing.assert_array_equal(a.depth_valid, b.depth_valid)
  np.testing.assert_allclose(a.flow, b.flow)


def test_camera_behind_the_scene_sees_nothing_valid(toy):
  # Behind the back wall looking back at the source camera: every surface faces away
  # (culled) and everything it could see was unobserved, so nothing may be valid.
  target = G.look_at([0.0, 7.0, 1.5], [0.0, -4.0, 1.5])
  c = geometrize(toy["depth"], toy["K"], toy["pose"], target, toy["seg"])
  assert c.depth_valid.sum() == 0


def test_unknown_motion_gives_no_flow_and_no_depth(toy):
  motions = {0: np.eye(4), 1: tf.translation_matrix([0.2, 0, 0]), 3: np.eye(4)}  # 2 unknown
  c = geometrize(toy["depth"], toy["K"], toy["pose"], toy["pose"], toy["seg"], motions)
  assert not c.flow_valid[toy["seg"] == 2].any()
  assert c.flow_valid[toy["seg"] != 2].all()
  assert (c.hit_kind == HIT_UNKNOWN_SURFACE).any()
  assert not c.depth_valid[c.hit_label == 2].any()


def test_patch_valid_requires_every_pixel(toy):
  c = geometrize(toy["depth"], toy["K"], toy["pose"], toy["pose"], toy["seg"])
  p = c.patch_valid(8)
  assert p.shape == (SIZE // 8, SIZE // 8)
  expected = c.depth_valid.reshape(6, 8, 6, 8).all(axis=(1, 3))
  np.testing.assert_array_equal(p, expected)
  c.depth_valid[3, 3] = False
  assert not c.patch_valid(8)[0, 0]
  assert c.patch_valid(8, "flow").all()
  with pytest.raises(ValueError, match="patch"):
    c.patch_valid(7)


@pytest.mark.parametrize("bad", [np.zeros((SIZE, SIZE), np.float32), np.full((SIZE, SIZE), np.nan, np.float32)])
def test_all_invalid_depth_gives_all_invalid_result(toy, bad):
  c = geometrize(bad, toy["K"], toy["pose"], toy["pose"])
  assert not c.depth_valid.any() and not c.flow_valid.any()
  c = geometrize(bad, toy["K"], toy["pose"], toy["pose"], config=GeometrizerConfig(undersurface="marching_cubes"))
  assert not c.depth_valid.any()


def _scaled(pose, s):
  p = pose.copy()
  p[:3, :3] *= s
  return p


@pytest.mark.parametrize(
  "change, match",
  [
    (dict(pose=lambda t: _scaled(t["pose"], 1.1)), "pose: not SE"),
    (dict(target_pose=lambda t: _scaled(t["pose"], -1.0)), "target_pose"),
    (dict(pose=lambda t: t["pose"][:3]), r"pose must be a \(4, 4\)"),
    (dict(K=lambda t: np.diag([0.0, 1.0, 1.0])), "K is singular"),
    (dict(K=lambda t: np.eye(2)), "K must be"),
    (dict(depth=lambda t: t["depth"].astype(np.int32)), "depth must be a float"),
    (dict(depth=lambda t: -t["depth"]), "negative"),
    (dict(depth=lambda t: t["depth"][None]), "depth must be"),
    (dict(seg=lambda t: t["seg"][:-1]), "seg must have"),
    (dict(seg=lambda t: t["seg"].astype(np.float32)), "integer labels"),
    (dict(motions=lambda t: {1: np.diag([2.0, 1, 1, 1])}), r"motions\[1\]"),
    (dict(motions=lambda t: {"a": np.eye(4)}), "integer labels"),
    (dict(motions=lambda t: [np.eye(4)]), "dict"),
  ],
)
def test_bad_input_raises_naming_the_argument(toy, change, match):
  args = dict(depth=toy["depth"], K=toy["K"], pose=toy["pose"], target_pose=toy["pose"], seg=toy["seg"], motions=None)
  for key, make in change.items():
    args[key] = make(toy)
  with pytest.raises(ValueError, match=match):
    geometrize(**args)


def test_marching_cubes_reference_agrees_with_closed_form_mesh(toy):
  target = G.look_at([1.0, -3.5, 2.3], [0.0, 0.3, 0.4])
  motions = {0: np.eye(4), 1: tf.translation_matrix([0.25, 0, 0]), 2: np.eye(4), 3: tf.rotation_matrix(0.5, [0, 0, 1])}
  a = geometrize(toy["depth"], toy["K"], toy["pose"], target, toy["seg"], motions)
  b = geometrize(
    toy["depth"],
    toy["K"],
    toy["pose"],
    target,
    toy["seg"],
    motions,
    config=GeometrizerConfig(undersurface="marching_cubes"),
  )
  assert np.mean(a.depth_valid == b.depth_valid) > 0.98
  assert np.mean(a.hit_kind == b.hit_kind) > 0.98


def test_moved_object_carries_its_own_hidden_back():
  # Turn the box 180 degrees and slide it towards the camera: its unseen back now faces the
  # camera. Its hidden slab must hide what lies behind it (the literal paper would drag the
  # whole scene's hidden volume along; no slab at all would show the floor through it).
  size = 64
  world, K = G.toy_world(), G.intrinsics(size)
  pose = G.look_at([0.3, -4.0, 2.0], [0.0, 0.3, 0.4])
  src = G.GroundTruth.build(world, world, K, pose, pose, (size, size))
  turn = tf.translation_matrix([-0.8, -0.6, 0]) @ tf.rotation_matrix(np.pi, [0, 0, 1], [1.1, 0.8, 0.35])
  motions = {0: np.eye(4), 1: np.eye(4), 2: turn, 3: np.eye(4)}
  gt = G.GroundTruth.build(world, G.moved(world, motions), K, pose, pose, (size, size), motions=motions)
  c = geometrize(src.source_depth, K, pose, pose, np.maximum(src.source_seg, 0), motions)
  unseen_back = (gt.target_seg == 2) & ~gt.covisible
  assert unseen_back.sum() >= 30
  assert c.depth_valid[unseen_back].mean() <= 0.2
  assert G.evaluate(c, gt)["precision"] >= 0.99


def test_geometry_never_imports_jax():
  # Static check of every module (the test process itself may have jax loaded by others).
  import ast
  import pathlib

  import geometry

  for path in pathlib.Path(geometry.__file__).parent.glob("*.py"):
    for node in ast.walk(ast.parse(path.read_text())):
      names = (
        [a.name for a in node.names]
        if isinstance(node, ast.Import)
        else [node.module or ""]
        if isinstance(node, ast.ImportFrom)
        else []
      )
      for name in names:
        assert name.split(".")[0] not in ("jax", "jaxlib", "flax", "p3sim_jax", "data_pipeline"), (path, name)


def test_non_square_image_and_off_centre_principal_point():
  world, shape = G.toy_world(), (40, 72)
  K = np.array([[50.0, 0, 37.3], [0, 55.0, 20.1], [0, 0, 1]])
  pose, target = G.look_at([0.3, -4, 2], [0, 0.3, 0.4]), G.look_at([0.8, -3.7, 2.2], [0, 0.3, 0.4])
  src = G.GroundTruth.build(world, world, K, pose, pose, shape)
  seg = np.maximum(src.source_seg, 0)
  same = geometrize(src.source_depth, K, pose, pose, seg)
  rel = np.abs(same.depth - src.source_depth)[same.depth_valid] / src.source_depth[same.depth_valid]
  assert same.depth.shape == shape and same.depth_valid.mean() > 0.85 and rel.max() < 1e-4
  r = G.evaluate(
    geometrize(src.source_depth, K, pose, target, seg), G.GroundTruth.build(world, world, K, pose, target, shape)
  )
  assert r["precision"] >= 0.99 and r["recall"] >= 0.9 and r["flow_max_err_px"] < 1e-3
