"""The synthetic world's ground truth, checked against computations independent of the renderer:
analytic ray-box intersection for the room, trimesh ray casting for objects."""

import numpy as np
import pytest
import trimesh

from data_pipeline.synthetic import SyntheticConfig, generate_clip, sample_scene

SIZE = 64
CFG = SyntheticConfig(size=SIZE, frames=3)
SEEDS = (3, 11)  # a pan and a mixed trajectory with moving objects (checked below)


@pytest.fixture(scope="module")
def clips():
  return {s: generate_clip(s, CFG) for s in SEEDS}


def _rays(K, pose, rows, cols):
  """World ray origins and directions scaled so that the ray parameter is z-depth."""
  pix = np.stack([cols, rows, np.ones_like(rows)], axis=-1).astype(np.float64)
  d_cam = pix @ np.linalg.inv(K).T  # z component 1
  return np.broadcast_to(pose[:3, 3], d_cam.shape), d_cam @ pose[:3, :3].T


def _project(X, K, pose):
  cam = (X - pose[:3, 3]) @ pose[:3, :3]
  uv = cam @ K.T
  return uv[:, :2] / uv[:, 2:3], cam[:, 2]


def _room_depth(scene, K, pose):
  """z-depth of the room's inside (an axis-aligned box) at every pixel, analytically."""
  verts = np.concatenate([s.mesh.vertices for s in scene.room])
  lo, hi = verts.min(0), verts.max(0)
  rows, cols = np.mgrid[0:SIZE, 0:SIZE]
  o, d = _rays(K, pose, rows.ravel(), cols.ravel())
  with np.errstate(divide="ignore", invalid="ignore"):
    t = np.stack([(lo - o) / d, (hi - o) / d], axis=-1)
  t = np.where(t > 0, t, np.inf).min(axis=(1, 2))
  return t.reshape(SIZE, SIZE)


def test_trajectories_and_motion_present(clips):
  kinds = {clips[s].meta["trajectory"] for s in SEEDS}
  assert kinds & {"pan", "mixed", "orbit", "dolly"}, kinds
  for s in SEEDS:
    motions = clips[s].motions(0, 1)
    assert any(not np.allclose(m, np.eye(4)) for label, m in motions.items() if label), "no moving object"


def test_room_depth_matches_analytic_planes(clips):
  for s in SEEDS:
    clip, scene = clips[s], sample_scene(s, CFG)
    for t in range(CFG.frames):
      truth = _room_depth(scene, clip.K, clip.poses[t])
      room = clip.seg[t] == 0
      assert room.mean() > 0.3
      rel = np.abs(clip.depth[t][room] - truth[room]) / truth[room]
      assert np.median(rel) < 1e-5 and rel.max() < 1e-4, (s, t, rel.max())


def test_labels_match_ray_cast(clips):
  for s in SEEDS:
    clip, scene = clips[s], sample_scene(s, CFG)
    meshes = scene.world_meshes(1)
    combined = trimesh.util.concatenate([m for _, m in meshes])
    face_label = np.concatenate([np.full(len(m.faces), lab) for lab, m in meshes])
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    o, d = _rays(clip.K, clip.poses[1], rows.ravel(), cols.ravel())
    _, ray_idx, tri = combined.ray.intersects_location(o, d, multiple_hits=False)
    labels = np.full(SIZE * SIZE, -1)
    labels[ray_idx] = face_label[tri]
    agree = (labels.reshape(SIZE, SIZE) == clip.seg[1]).mean()
    assert agree > 0.99, agree  # only silhouette pixels may differ (rasterisation rule)


def test_flow_is_exact_against_independent_ray_cast(clips):
  """A pixel's surface point (ray-cast, not read from the depth map), moved by its object's
  motion and projected into t+1, lands where the flow says, to 1e-3 px."""
  for s in SEEDS:
    clip, scene = clips[s], sample_scene(s, CFG)
    t = 0
    meshes = scene.world_meshes(t)
    combined = trimesh.util.concatenate([m for _, m in meshes])
    face_label = np.concatenate([np.full(len(m.faces), lab) for lab, m in meshes])
    rows, cols = np.nonzero(clip.flow_valid[t])
    o, d = _rays(clip.K, clip.poses[t], rows, cols)
    loc, ray_idx, tri = combined.ray.intersects_location(o, d, multiple_hits=False)
    label = face_label[tri]
    keep = label == clip.seg[t][rows[ray_idx], cols[ray_idx]]  # silhouette pixels aside
    loc, ray_idx, label = loc[keep], ray_idx[keep], label[keep]
    moved = np.empty_like(loc)
    for lab in np.unique(label):
      m = label == lab
      if lab == 0:
        M = np.eye(4)
      else:
        obj = next(o for o in scene.objects if o.label == lab)
        M = obj.pose(t + 1) @ np.linalg.inv(obj.pose(t))
      moved[m] = loc[m] @ M[:3, :3].T + M[:3, 3]
    xy, _ = _project(moved, clip.K, clip.poses[t + 1])
    r, c = rows[ray_idx], cols[ray_idx]
    predicted = np.stack([c, r], axis=-1) + clip.flow[t][r, c]
    err = np.abs(predicted - xy).max(axis=1)
    assert len(err) > 0.9 * len(rows)
    assert np.percentile(err, 99.5) < 1e-3, np.percentile(err, 99.5)
    moving = label > 0
    assert np.abs(clip.flow[t][r[moving], c[moving]]).max() > 0.1  # objects really move


def test_flow_validity_is_a_depth_test(clips):
  """Valid flow lands in frame t+1 on the same label at the t+1 depth; pixels whose moved
  point is hidden in t+1 (an independent ray cast finds something nearer) are invalid."""
  for s in SEEDS:
    clip, scene = clips[s], sample_scene(s, CFG)
    t = 0
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    flow, valid = clip.flow[t], clip.flow_valid[t]
    assert 0.5 < valid.mean() < 1.0
    land = np.round(np.stack([cols + flow[..., 0], rows + flow[..., 1]], -1)).astype(int)  # nearest
    r1, c1 = land[valid][:, 1], land[valid][:, 0]
    assert np.all((r1 >= 0) & (r1 < SIZE) & (c1 >= 0) & (c1 < SIZE))
    assert np.all(clip.seg[t + 1][r1, c1] == clip.seg[t][valid])
    # Moved 3D points from the clip's depth; an independent ray cast in t+1 towards them.
    from data_pipeline.synthetic.flow import backproject

    X = backproject(clip.depth[t], clip.K, clip.poses[t]).reshape(-1, 3)
    seg0 = clip.seg[t].ravel()
    motions = clip.motions(t, t + 1)
    moved = np.stack([motions[int(l)][:3, :3] @ x + motions[int(l)][:3, 3] for x, l in zip(X, seg0)])
    meshes = scene.world_meshes(t + 1)
    combined = trimesh.util.concatenate([m for _, m in meshes])
    eye = clip.poses[t + 1][:3, 3]
    dirs = moved - eye
    dist = np.linalg.norm(dirs, axis=1)
    loc, ray_idx, _ = combined.ray.intersects_location(
      np.tile(eye, (len(dirs), 1)), dirs / dist[:, None], multiple_hits=False
    )
    first = np.full(len(dirs), np.inf)
    first[ray_idx] = np.linalg.norm(loc - eye, axis=1)
    occluded = first < dist * 0.95  # clearly something in front
    assert occluded.sum() > 10, "seeds should contain occlusions"
    assert not np.any(valid.ravel()[occluded])


def test_static_scene_has_zero_flow_everywhere_valid():
  cfg = SyntheticConfig(size=SIZE, frames=2, trajectory_probs=(1, 0, 0, 0, 0), static_object_prob=1.0)
  clip = generate_clip(5, cfg)
  assert clip.meta["trajectory"] == "static"
  assert clip.flow_valid.mean() > 0.999
  assert np.abs(clip.flow[clip.flow_valid]).max() < 1e-3
  np.testing.assert_array_equal(clip.rgb[0], clip.rgb[1])


def test_deterministic_by_seed(clips):
  again = generate_clip(SEEDS[0], CFG)
  first = clips[SEEDS[0]]
  for field in ("rgb", "depth", "seg", "flow", "flow_valid", "poses", "object_poses", "K"):
    np.testing.assert_array_equal(getattr(again, field), getattr(first, field), err_msg=field)
  other = clips[SEEDS[1]]
  assert not np.array_equal(other.rgb, first.rgb)


def test_rgb_has_structure(clips):
  """Textures: every frame has strong local gradients (not flat colours)."""
  for clip in clips.values():
    gy = np.abs(np.diff(clip.rgb, axis=1)).mean()
    assert gy > 0.01 and clip.rgb.std() > 0.1


def test_supersampled_rgb_is_antialiased_and_leaves_geometry_exact():
  """supersample=2 box-filters a 2x render: depth/labels/flow are the same point samples, and
  RGB converges to the pixel-area integral (approximated by a 4x render)."""
  render = lambda s: generate_clip(7, SyntheticConfig(size=64, frames=2, supersample=s))
  aliased, smooth, reference = render(1), render(2), render(4)
  np.testing.assert_array_equal(smooth.depth, aliased.depth)
  np.testing.assert_array_equal(smooth.seg, aliased.seg)
  np.testing.assert_array_equal(smooth.flow, aliased.flow)
  err = lambda c: np.abs(c.rgb.astype(np.float64) - reference.rgb).mean()
  assert abs(smooth.rgb.mean() - aliased.rgb.mean()) < 0.01  # same exposure: a filter, not another render
  assert err(smooth) < 0.7 * err(aliased)
  with pytest.raises(ValueError, match="supersample"):
    SyntheticConfig(supersample=0)
