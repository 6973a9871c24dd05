"""The MuJoCo clip families: ground truth checked by independent ray casts of the true meshes
(labels, depth, flow of rigid and cloth pixels), the physics doing what each family says,
metadata, determinism."""

import numpy as np
import pytest
import trimesh

from data_pipeline.clip_format import validate
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.families import FAMILIES, sample_physics_scene
from experiments.make_synthetic import clip_names

SIZE = 64
CFG = SyntheticConfig(size=SIZE, frames=3)
SEED = 2


@pytest.fixture(scope="module")
def clips():
  return {f: (generate_clip(SEED, CFG, family=f), sample_physics_scene(SEED, f, CFG)) for f in FAMILIES}


def _rays(K, pose, rows, cols):
  pix = np.stack([cols, rows, np.ones_like(rows)], axis=-1).astype(np.float64)
  d_cam = pix @ np.linalg.inv(K).T  # z component 1: the ray parameter is z-depth
  return np.broadcast_to(pose[:3, 3], d_cam.shape), d_cam @ pose[:3, :3].T


def _cast(scene, t, K, pose, rows, cols):
  """(hit point, ray index, label, face within its own mesh, mesh) of the first hits."""
  meshes = scene.world_meshes(t)
  combined = trimesh.util.concatenate([m for _, m in meshes])
  face_label = np.concatenate([np.full(len(m.faces), lab) for lab, m in meshes])
  face_start = np.cumsum([0] + [len(m.faces) for _, m in meshes])[:-1]
  face_local = np.concatenate([np.arange(len(m.faces)) for _, m in meshes])
  o, d = _rays(K, pose, rows, cols)
  loc, ray_idx, tri = combined.ray.intersects_location(o, d, multiple_hits=False)
  return loc, ray_idx, face_label[tri], face_local[tri], combined, tri, face_start


def test_every_family_is_valid_and_named(clips):
  for fam, (clip, _) in clips.items():
    validate(clip)
    assert clip.meta["family"] == fam and clip.meta["physics"]["engine"] == "mujoco"
    assert set(clip.meta["driven"]) <= set(np.unique(clip.seg[0]).tolist()) | set(clip.object_labels.tolist()) | set(
      clip.meta["deformable"]
    )
    assert len(np.unique(clip.seg[0])) >= 2, fam  # objects in view
  assert clips["collision"][0].meta["driven"] == [1]
  assert clips["drop"][0].meta["driven"] == []
  assert clips["agents"][0].meta["agents"] == clips["agents"][0].object_labels.tolist()
  deform, scene = clips["deformable"]
  cloth = deform.meta["deformable"][0]
  assert deform.meta["driven"] == [cloth] and deform.meta["grasp"]["label"] == cloth
  assert cloth not in deform.object_labels.tolist()  # no SE(3): motion unknown to Clip.motions
  assert cloth not in deform.motions(0, 1)
  assert (deform.seg[0] == cloth).sum() > 20
  # The token store keeps a deformable clip's own (simulated) flow instead of Gamma's, which
  # would have none on the cloth.
  from data_pipeline.pair_flow import can_compute

  assert not can_compute(deform) and can_compute(clips["collision"][0])


def test_labels_and_depth_match_ray_cast(clips):
  rows, cols = (a.ravel() for a in np.mgrid[0:SIZE, 0:SIZE])
  for fam, (clip, scene) in clips.items():
    t = 1
    loc, ray_idx, label, *_ = _cast(scene, t, clip.K, clip.poses[t], rows, cols)
    labels = np.full(SIZE * SIZE, -1)
    labels[ray_idx] = label
    agree = (labels.reshape(SIZE, SIZE) == clip.seg[t]).mean()
    assert agree > 0.985, (fam, agree)  # silhouette pixels only (rasterisation rule)
    z = ((loc - clip.poses[t][:3, 3]) @ clip.poses[t][:3, :3])[:, 2]
    same = labels[ray_idx] == clip.seg[t].ravel()[ray_idx]
    rel = np.abs(clip.depth[t].ravel()[ray_idx] - z) / z
    assert np.median(rel[same]) < 1e-5 and np.percentile(rel[same], 99) < 1e-3, (fam, np.percentile(rel[same], 99))


def test_flow_is_exact_for_rigid_and_cloth_pixels(clips):
  """A pixel's ray-cast surface point, moved by its object's simulated pose change (rigid) or
  by its triangle's simulated vertices at t+1 (cloth, same barycentric coordinates), lands
  where the flow says."""
  for fam, (clip, scene) in clips.items():
    t = 0
    rows, cols = np.nonzero(clip.flow_valid[t])
    loc, ray_idx, label, face, combined, tri, _ = _cast(scene, t, clip.K, clip.poses[t], rows, cols)
    keep = label == clip.seg[t][rows[ray_idx], cols[ray_idx]]
    loc, ray_idx, label, face, tri = loc[keep], ray_idx[keep], label[keep], face[keep], tri[keep]
    moved = np.empty_like(loc)
    cloth = scene.cloth
    for lab in np.unique(label):
      m = label == lab
      if cloth is not None and lab == cloth.label:
        bary = trimesh.triangles.points_to_barycentric(combined.triangles[tri[m]], loc[m])
        nf = len(cloth.faces)  # two-sided: faces [nf, 2 nf) are the same triangles wound backwards
        corners = np.where((face[m] < nf)[:, None], cloth.faces[face[m] % nf], cloth.faces[face[m] % nf][:, ::-1])
        moved[m] = np.einsum("nc,ncx->nx", bary, cloth.vertices[t + 1][corners])
        continue
      M = np.eye(4)
      if lab:
        obj = next(o for o in scene.objects if o.label == lab)
        M = obj.pose(t + 1) @ np.linalg.inv(obj.pose(t))
      moved[m] = loc[m] @ M[:3, :3].T + M[:3, 3]
    cam = (moved - clip.poses[t + 1][:3, 3]) @ clip.poses[t + 1][:3, :3]
    uv = cam @ clip.K.T
    xy = uv[:, :2] / uv[:, 2:3]
    r, c = rows[ray_idx], cols[ray_idx]
    err = np.abs(np.stack([c, r], -1) + clip.flow[t][r, c] - xy).max(axis=1)
    assert len(err) > 0.9 * len(rows), fam
    assert np.percentile(err, 99.5) < 2e-3, (fam, np.percentile(err, 99.5))
    if cloth is not None:
      on_cloth = label == cloth.label
      assert on_cloth.sum() > 20 and np.abs(clip.flow[t][r[on_cloth], c[on_cloth]]).max() > 0.5  # it deforms


def test_physics_does_what_each_family_says():
  cfg = SyntheticConfig(size=32, frames=8)
  col = sample_physics_scene(0, "collision", cfg)
  travel = {o.label: np.linalg.norm(o.poses[-1, :3, 3] - o.poses[0, :3, 3]) for o in col.objects}
  assert travel[1] > 0.3  # the thrown object
  assert max(v for k, v in travel.items() if k != 1) > 0.02, travel  # something it hit responds
  drop = sample_physics_scene(0, "drop", cfg)
  for o in drop.objects:
    assert o.poses[-1, 2, 3] < o.poses[0, 2, 3] - 0.05  # falls
    for t in range(cfg.frames):  # never through the floor
      assert (o.mesh.vertices @ o.poses[t, :3, :3].T + o.poses[t, :3, 3])[:, 2].min() > -0.03
  agents = sample_physics_scene(0, "agents", cfg)
  for o in agents.objects:
    assert np.linalg.norm(o.poses[-1, :2, 3] - o.poses[0, :2, 3]) > 0.05  # each one drives itself
  deform = sample_physics_scene(0, "deformable", cfg)
  cloth = deform.cloth
  grasp = cloth.grasp_points
  assert np.linalg.norm(grasp[-1] - grasp[0]) > 0.15  # the grasp point is moved on its path
  # The mocap holds the vertex we meant (flexcomp's vertex order is ours) and drags it along.
  lag = np.linalg.norm(grasp - cloth.grasp_targets, axis=1)
  assert lag[0] < 0.03 and lag.max() < 0.1, lag
  spread = np.linalg.norm(cloth.vertices[-1] - cloth.vertices[0], axis=1)
  assert spread.max() > 0.15 and np.ptp(spread) > 0.1  # the rest deforms, not a rigid shift


def test_deterministic_by_seed_and_family(clips):
  clip, _ = clips["collision"]
  again = generate_clip(SEED, CFG, family="collision")
  for field in ("rgb", "depth", "seg", "flow", "flow_valid", "poses", "object_poses"):
    np.testing.assert_array_equal(getattr(again, field), getattr(clip, field), err_msg=field)
  assert not np.array_equal(clips["drop"][0].rgb, clip.rgb)
  with pytest.raises(ValueError, match="unknown physics family"):
    sample_physics_scene(0, "explosions", CFG)


def test_make_synthetic_assigns_families_round_robin():
  plan = clip_names("procedural,deformable", 10, 3)
  assert plan == [
    ("synthetic_000010", "procedural", 10),
    ("deformable_000011", "deformable", 11),
    ("synthetic_000012", "procedural", 12),
  ]
  with pytest.raises(ValueError, match="families"):
    clip_names("procedural,bogus", 0, 2)
