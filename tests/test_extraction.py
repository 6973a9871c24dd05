"""Scene and object extraction from the memory: exported meshes (PLY, GLB) read back, their
colours are the frames' where observed, objects are completed by their undersurface, the
pictures show them, and bad input fails clearly."""

import numpy as np
import pytest
import trimesh

from data_pipeline.synthetic import SyntheticConfig, generate_clip
from geometry import SceneMemory
from geometry.extraction import colour_vertices, export_extraction, object_mesh, scene_map, turntable

SIZE = 64


@pytest.fixture(scope="module")
def scene():
  clip = generate_clip(3, SyntheticConfig(size=SIZE, frames=2, static_object_prob=1.0))
  memory = SceneMemory(resolution=32)
  frames = []
  for t in range(2):
    memory.integrate(clip.depth[t], clip.K, clip.poses[t], clip.seg[t], clip.motions(t - 1, t) if t else None)
    frames.append((clip.rgb[t], clip.depth[t], clip.K, clip.poses[t]))
  return clip, memory, frames


def test_scene_map_colours_are_the_frames(scene):
  clip, memory, frames = scene
  mesh = scene_map(memory, frames)
  assert len(mesh.faces) > 1000
  colours, seen = colour_vertices(mesh.vertices, frames[:1])
  assert seen.mean() > 0.5
  # A vertex seen in frame 0 projects onto the pixel whose colour it carries (up to frame 1's share).
  cam = (mesh.vertices[seen] - clip.poses[0][:3, 3]) @ clip.poses[0][:3, :3]
  uv = cam @ clip.K.T
  c, r = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
  np.testing.assert_allclose(colours[seen], clip.rgb[0][r, c], atol=1e-6)


def test_objects_are_completed_and_exported(scene, tmp_path):
  clip, memory, frames = scene
  label = int(max(set(memory.labels) - {0}, key=lambda lab: (clip.seg[0] == lab).sum()))
  obj = object_mesh(memory, label, frames)
  surface = memory.surface_mesh(label)
  assert len(obj.vertices) > len(surface.vertices)  # the undersurface closes it
  assert obj.extents[np.argmax(obj.extents)] >= surface.extents.max() - 1e-9
  for fmt in ("ply", "glb"):
    paths = export_extraction(memory, tmp_path / fmt, frames, fmt=fmt)
    assert set(paths) == {"scene_map"} | {f"object_{lab}" for lab in memory.labels if lab}
    back = trimesh.load(paths[f"object_{label}"], force="mesh")
    assert len(back.faces) == len(obj.faces)
    np.testing.assert_allclose(np.sort(back.vertices[:, 2]), np.sort(obj.vertices[:, 2]), atol=1e-5)
    assert not list((tmp_path / fmt).glob(".*tmp"))  # nothing half-written left behind
  pic = turntable(obj, size=48, views=3)
  assert pic.shape == (48, 144, 3)
  assert (pic < 0.95).any(axis=-1).mean() > 0.05  # the object is in every view, not a white frame
  for i in range(3):
    assert (pic[:, 48 * i : 48 * (i + 1)] < 0.95).any(axis=-1).mean() > 0.02


def test_bad_input(scene, tmp_path):
  _, memory, frames = scene
  with pytest.raises(ValueError, match="fmt"):
    export_extraction(memory, tmp_path, frames, fmt="obj")
  with pytest.raises(ValueError, match="not in the memory"):
    object_mesh(memory, 99, frames)
  with pytest.raises(ValueError, match="rgb, depth, K, pose"):
    scene_map(memory, [(frames[0][0], frames[0][1])])
  with pytest.raises(ValueError, match="integrate"):
    scene_map(SceneMemory(), None)
