"""mu (geometry.SceneMemory) against ray-cast ground truth on the synthetic world."""

import numpy as np
import pytest
import trimesh

from data_pipeline.synthetic import SyntheticConfig, sample_scene
from geometry import GeometrizerConfig, MemoryConfig, SceneMemory
from geometry import groundtruth as G
from geometry.block_isosurface import BlockIsosurface
from geometry.conditioning import ObjectGeometry, render_sparse_depth, reproject_flow
from geometry.geometrizer import frame_geometry
from geometry.isosurface import free_space_boundary

SIZE = 64
ORBIT_SEED = 7
ORBIT = (0.0, 0.0, 0.0, 1.0, 0.0)  # trajectory_probs: always an orbiting camera


def _frame(world, scene, t):
  P = scene.camera_poses[t]
  gt = G.GroundTruth.build(world, world, scene.K, P, P, (SIZE, SIZE))
  return gt.source_depth, np.maximum(gt.source_seg, 0).astype(np.int32), P


def _motions(scene, t0, t1):
  out = {0: np.eye(4)}
  for label, a, b in zip(scene.labels, scene.object_poses(t0), scene.object_poses(t1)):
    out[int(label)] = b @ np.linalg.inv(a)
  return out


def _coverage(memory, samples, tol):
  """Number of true surface samples within tol of the fused surface mesh."""
  verts, faces = [], []
  for label in memory.labels:
    m = memory.surface_mesh(label)
    faces.append(m.faces + sum(len(v) for v in verts))
    verts.append(m.vertices)
  fused = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
  return int(np.sum(G.surface_distance([(0, fused)], samples, max_edge=0.2) < tol))


def _subsample(points, n=1500):
  return points[:: max(1, len(points) // n)]


@pytest.fixture(scope="module")
def static_run():
  scene = sample_scene(ORBIT_SEED, SyntheticConfig(size=SIZE, frames=9, trajectory_probs=ORBIT))
  world = scene.world_meshes(0)
  samples, _ = G.surface_samples(world, 0.15)
  seen = np.zeros(len(samples), bool)
  memory = SceneMemory()
  history = []
  for t in (0, 4, 8):
    depth, seg, P = _frame(world, scene, t)
    before = memory.hidden_volume(0).free.copy() if memory.frames else None
    memory.integrate(depth, scene.K, P, seg)
    seen |= G.visible_from(world, samples, scene.K, P, (SIZE, SIZE))
    history.append(
      dict(
        before=before,
        after=memory.hidden_volume(0).free.copy(),
        covered=_coverage(memory, samples[seen], 0.02),
        seen=int(seen.sum()),
        points=memory.surface_points(),
      )
    )
  return scene, world, memory, history


def test_fused_points_lie_on_the_true_surface(static_run):
  _, world, _, history = static_run
  distance = G.SurfaceDistance(world)
  for h in history:
    pts = h["points"]
    assert len(pts) > 1000
    assert np.mean(distance(_subsample(pts)) < 0.02) >= 0.95


def test_coverage_grows_with_every_view(static_run):
  _, _, _, history = static_run
  covered = [h["covered"] for h in history]
  assert all(b > a for a, b in zip(covered, covered[1:])), covered
  # Most of what any view saw is in memory; the rest is grazing surfaces and label borders.
  assert covered[-1] >= 0.7 * history[-1]["seen"]


def test_carving_is_monotone(static_run):
  _, _, _, history = static_run
  for h in history[1:]:
    assert np.all(h["after"] >= h["before"])
    assert np.sum(h["after"] > h["before"]) > 0  # and new views do carve


def test_memory_geometrize_matches_ground_truth(static_run):
  scene, world, memory, _ = static_run
  target = scene.camera_poses[6]
  views = [scene.camera_poses[t] for t in (0, 4)]
  gt = G.GroundTruth.build(
    world, world, scene.K, scene.camera_poses[8], target, (SIZE, SIZE), other_source_poses=views
  )  # covisible: seen by any integrated view
  r = G.evaluate(memory.geometrize(target), gt)
  assert r["precision"] >= 0.97 and r["recall"] >= 0.65
  # Every frame counts: the last frame alone covers less of the target view.
  single = SceneMemory()
  depth, seg, P = _frame(world, scene, 8)
  single.integrate(depth, scene.K, P, seg)
  assert G.evaluate(single.geometrize(target), gt)["recall"] < r["recall"] - 0.03
  assert r["flow_max_err_px"] <= 0.05 and r["flow_coverage"] >= 0.99


def test_query_returns_earlier_frames_and_rejects_bad_t(static_run):
  _, _, memory, _ = static_run
  snap = memory.query(0)
  np.testing.assert_allclose(np.sort(snap.surface_points(), 0), np.sort(memory.surface_points(), 0))
  with pytest.raises(ValueError, match="t must be"):
    memory.query(memory.frames)


def test_export_and_picture(static_run, tmp_path):
  _, _, memory, _ = static_run
  paths = memory.export(tmp_path)
  names = {p.name for p in paths}
  assert "scene_points.ply" in names and "surface_0.ply" in names and "undersurface_0.ply" in names
  loaded = trimesh.load(tmp_path / "surface_0.ply")
  assert len(loaded.faces) == len(memory.surface_mesh(0).faces)
  assert memory.export(tmp_path / "glb", fmt="glb")[0].name == "scene.glb"
  picture = memory.render_picture()
  assert picture.shape == (SIZE, SIZE, 3) and picture.dtype == np.float32 and picture.max() > 0.3


@pytest.fixture(scope="module")
def moving_run():
  cfg = SyntheticConfig(size=SIZE, frames=4, static_object_prob=0.0, tumble_prob=0.0)
  scene = sample_scene(3, cfg)
  memory = SceneMemory()
  snaps = []
  for t in range(4):
    world = scene.world_meshes(t)
    depth, seg, P = _frame(world, scene, t)
    memory.integrate(depth, scene.K, P, seg, None if t == 0 else _motions(scene, t - 1, t))
    snaps.append({label: memory.surface_points(label) for label in memory.labels})
  return scene, memory, snaps


def test_fused_surface_follows_a_moving_object(moving_run):
  scene, memory, snaps = moving_run
  movers = [o.label for o in scene.objects if np.linalg.norm(o.velocity) > 0 and o.label in memory.labels]
  assert movers
  for t, snap in enumerate(snaps):
    world = dict((label, m) for label, m in scene.world_meshes(t) if label in movers)
    for label in movers:
      if label in snap and len(snap[label]):
        assert np.mean(G.surface_distance([(label, world[label])], _subsample(snap[label])) < 0.02) >= 0.95


def test_query_undoes_object_motion(moving_run):
  scene, memory, _ = moving_run
  snap = memory.query(0)
  label = next(o.label for o in scene.objects if np.linalg.norm(o.velocity) > 0 and o.label in snap.objects)
  mesh0 = dict(scene.world_meshes(0))[label]
  assert np.mean(G.surface_distance([(label, mesh0)], _subsample(snap.surface_points(label))) < 0.02) >= 0.95


def test_unknown_motion_forgets_the_object():
  scene = sample_scene(ORBIT_SEED, SyntheticConfig(size=SIZE, frames=3))
  world = scene.world_meshes(0)
  memory = SceneMemory(resolution=32)
  d0, s0, P0 = _frame(world, scene, 0)
  memory.integrate(d0, scene.K, P0, s0)
  label = int(scene.labels[0])
  n_before = len(memory.surface_mesh(label).faces)
  d1, s1, P1 = _frame(world, scene, 2)
  motions = {k: np.eye(4) for k in memory.labels if k != label}
  memory.integrate(d1, scene.K, P1, s1, motions)
  assert memory.query(0).objects.get(label) is None  # where it was at t=0 is unknown now
  if label in memory.labels:
    assert len(memory.surface_mesh(label).faces) <= n_before * 1.5


@pytest.mark.parametrize("policy", ["overwrite", "refine", "preserve"])
def test_policies_do_not_duplicate_a_surface_seen_twice(policy):
  scene = sample_scene(ORBIT_SEED, SyntheticConfig(size=SIZE, frames=2))
  world = scene.world_meshes(0)
  d, s, P = _frame(world, scene, 0)
  memory = SceneMemory(resolution=32, policy=policy)
  memory.integrate(d, scene.K, P, s)
  n = len(memory.surface_points())
  memory.integrate(d, scene.K, P, s)
  assert len(memory.surface_points()) <= 1.02 * n
  assert np.mean(G.surface_distance(world, _subsample(memory.surface_points(), 500), max_edge=0.2) < 0.02) >= 0.95


def test_memory_passes_the_shared_fields_to_gamma():
  shared = dict(epsilon=0.05, max_angle_deg=70.0, extent_scale=2.0, min_extent=0.2)
  gamma = MemoryConfig(resolution=32, policy="refine", **shared).geometrizer()
  assert gamma == GeometrizerConfig(**shared)


def test_empty_and_bad_input():
  memory = SceneMemory(resolution=16)
  K = G.intrinsics(SIZE)
  with pytest.raises(ValueError, match="empty"):
    memory.geometrize(np.eye(4))
  memory.integrate(np.zeros((SIZE, SIZE), np.float32), K, np.eye(4))
  c = memory.geometrize(np.eye(4))
  assert not c.depth_valid.any() and not c.flow_valid.any()
  with pytest.raises(ValueError, match="pose"):
    memory.integrate(np.ones((SIZE, SIZE), np.float32), K, np.diag([1.0, 1, -1, 1]))
  with pytest.raises(ValueError, match="differs"):
    memory.integrate(np.ones((8, 8), np.float32), K, np.eye(4))
  with pytest.raises(ValueError, match="policy"):
    MemoryConfig(policy="merge")
  with pytest.raises(ValueError, match="max_angle_deg"):  # the fields shared with Gamma are checked here too
    MemoryConfig(max_angle_deg=95.0)
  with pytest.raises(ValueError, match="label"):
    memory.surface_points(99)


# ---------------------------------------------------------------- incremental memory
# The memory remeshes its grids block by block as frames carve them and keeps the last frame's
# exact geometry from integrate to integrate. The reference below is how geometrize worked
# before: every grid remeshed whole by one marching-cubes pass, the last frame rebuilt per call.


def _whole_grid_undersurface(volume):
  field = np.pad(volume.free_field(), 1, constant_values=-1.0 if volume.claim_all else 1.0)
  return free_space_boundary(
    field, origin=volume.origin - volume.voxel, spacing=volume.voxel, transform=volume.world_from_grid
  )


def _reference_geometrize(memory, last, target, motions):
  """Gamma from the memory as a full rebuild: last = (depth, seg, P, K) of the last frame."""
  depth, seg, P, K = last
  valid = depth > 0
  objects = []
  for label in memory.labels:
    mesh = memory.surface_mesh(label)
    surface = (np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int32))
    objects.append(ObjectGeometry(label, surface, _whole_grid_undersurface(memory.hidden_volume(label))))
  shape = depth.shape
  sparse, sparse_valid, kind, label = render_sparse_depth(objects, motions, K, target, shape)
  exact = frame_geometry(depth, valid, seg, K, P, motions, memory.config.geometrizer())
  d1, v1, k1, l1 = render_sparse_depth(exact, motions, K, target, shape)
  sparse, sparse_valid = np.where(v1, d1, sparse), v1 | sparse_valid
  kind, label = np.where(v1, k1, kind), np.where(v1, l1, label)
  flow, flow_valid = reproject_flow(depth, valid, seg, K, P, target, motions)
  return dict(depth=sparse, depth_valid=sparse_valid, hit_kind=kind, hit_label=label, flow=flow, flow_valid=flow_valid)


def _assert_same_conditioning(cond, ref):
  for name in ("depth_valid", "hit_kind", "hit_label", "flow_valid"):
    np.testing.assert_array_equal(getattr(cond, name), ref[name], err_msg=name)
  np.testing.assert_allclose(cond.depth, ref["depth"], rtol=1e-6, atol=0)
  np.testing.assert_array_equal(cond.flow, ref["flow"])


def _assert_same_triangles(mine, whole, atol=1e-5):
  """Both meshes have the same triangles (same winding), whatever their vertex numbering."""
  from scipy.spatial import cKDTree

  (v1, f1), (v2, f2) = mine, whole
  assert len(f1) == len(f2)
  t1, t2 = np.asarray(v1, np.float64)[f1], np.asarray(v2, np.float64)[f2]
  rotations = np.concatenate([np.roll(t2, -k, axis=1) for k in range(3)]).reshape(-1, 9)
  distance, index = cKDTree(rotations).query(t1.reshape(-1, 9))
  assert distance.max() <= atol
  assert len(np.unique(index % len(f2))) == len(f2)  # one to one


def test_memory_geometrize_equals_a_full_rebuild_static(static_run):
  scene, world, memory, _ = static_run
  depth, seg, P = _frame(world, scene, 8)
  for t in (6, 2):
    target = scene.camera_poses[t]
    _assert_same_conditioning(
      memory.geometrize(target), _reference_geometrize(memory, (depth, seg, P, scene.K), target, None)
    )


def test_memory_geometrize_equals_a_full_rebuild_after_every_moving_frame():
  cfg = SyntheticConfig(size=SIZE, frames=4, static_object_prob=0.0, tumble_prob=0.0)
  scene = sample_scene(3, cfg)
  memory = SceneMemory()
  for t in range(4):
    depth, seg, P = _frame(scene.world_meshes(t), scene, t)
    memory.integrate(depth, scene.K, P, seg, None if t == 0 else _motions(scene, t - 1, t))
    for label in memory.labels:  # every grid's block mesh has the whole-grid triangles
      mine = memory.hidden_volume(label).undersurface()
      whole = _whole_grid_undersurface(memory.hidden_volume(label))
      _assert_same_triangles(mine, whole)
    ahead = t + 1 if t < 3 else 1  # the target: the next frame (after the last, an earlier one)
    motions = _motions(scene, t, ahead)
    unknown = dict(list(motions.items())[:-1])  # the last object's motion unknown
    for m in (motions, unknown):
      target = scene.camera_poses[ahead]
      cond = memory.geometrize(target, m)
      _assert_same_conditioning(cond, _reference_geometrize(memory, (depth, seg, P, scene.K), target, m))
      assert cond.depth_valid.any()


def _smooth_field(seed, shape=(37, 30, 21)):
  from scipy.ndimage import gaussian_filter

  rng = np.random.default_rng(seed)
  field = np.clip(8 * gaussian_filter(rng.standard_normal(shape), 2.5), -1, 1).astype(np.float32)
  field[field.shape[0] // 2, 3:9, 4] = 0.0  # nodes exactly at the level
  return field


def test_block_isosurface_equals_one_marching_cubes_pass():
  for seed in range(3):
    field = _smooth_field(seed)
    mine = BlockIsosurface(block=8).update(field)
    whole = free_space_boundary(field, origin=np.zeros(3), spacing=1.0)
    assert len(whole[1]) > 100
    _assert_same_triangles(mine, whole)


def _blocks_with_both_signs(field, block, blocks):
  """Brute force: the blocks (index triples) whose nodes hold a value > 0 and one <= 0."""
  out = set()
  for i, j, k in blocks:
    sub = field[i * block : (i + 1) * block + 1, j * block : (j + 1) * block + 1, k * block : (k + 1) * block + 1]
    if sub.max() > 0 and sub.min() <= 0:
      out.add((i, j, k))
  return out


def test_block_isosurface_remeshes_only_the_blocks_a_change_touches():
  grid = np.stack(np.meshgrid(*(np.arange(n) for n in (37, 30, 21)), indexing="ij"), -1)
  field = np.clip(np.linalg.norm(grid - 10.0, axis=-1) - 6.0, -1, 1).astype(np.float32)  # a ball
  surface = BlockIsosurface(block=8)  # 36 x 29 x 20 cells: 5 x 4 x 3 blocks of 8
  surface.update(field)
  every = [(i, j, k) for i in range(5) for j in range(4) for k in range(3)]
  meshed = len(_blocks_with_both_signs(field, 8, every))
  assert 0 < surface.blocks_meshed == meshed < 20  # blocks without a crossing are skipped
  surface.update(field.copy())
  assert surface.blocks_meshed == meshed  # nothing changed: nothing remeshed
  changed = field.copy()
  changed[24, 20, 12] = -0.5  # far outside the ball: the two blocks sharing it now cross
  # node 24 of axis 0 is the seam of blocks 2 and 3 there; 20 and 12 lie inside blocks 2 and 1
  touched = _blocks_with_both_signs(changed, 8, [(2, 2, 1), (3, 2, 1)])
  mine = surface.update(changed)
  assert surface.blocks_meshed == meshed + len(touched) and len(touched) == 2
  _assert_same_triangles(mine, free_space_boundary(changed, origin=np.zeros(3), spacing=1.0))
  with pytest.raises(ValueError, match="3-D"):
    surface.update(np.zeros((4, 4)))


def test_integrating_the_same_view_again_remeshes_nothing():
  scene = sample_scene(ORBIT_SEED, SyntheticConfig(size=SIZE, frames=2))
  d, s, P = _frame(scene.world_meshes(0), scene, 0)
  memory = SceneMemory(resolution=32)
  memory.integrate(d, scene.K, P, s)
  meshed = {label: memory.hidden_volume(label).blocks_meshed for label in memory.labels}
  assert all(meshed.values())
  memory.integrate(d, scene.K, P, s)  # carves nothing new
  assert {label: memory.hidden_volume(label).blocks_meshed for label in memory.labels} == meshed
