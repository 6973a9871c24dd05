"""generate_clip(seed, cfg, family): a scene of the synthetic world rendered into a Clip with exact ground truth.

`family` is "procedural" (scene.py: objects on scripted rigid paths) or one of PHYSICS_FAMILIES
(families.py: simulated with MuJoCo; physics_clip.py adds the cloth's render and flow).
Everything is a pure function of (seed, cfg, family).
"""

from __future__ import annotations

import numpy as np

from data_pipeline.clip_format import Clip
from data_pipeline.synthetic.config import CLIP_FAMILIES, SyntheticConfig
from data_pipeline.synthetic.flow import forward_flow
from data_pipeline.synthetic.render import SceneRenderer
from data_pipeline.synthetic.scene import sample_scene


def _procedural_meta(scene, name: str | None) -> dict:
  return {
    "name": name or f"synthetic_{scene.seed:06d}",
    "source": "synthetic",
    "seed": int(scene.seed),
    "trajectory": scene.trajectory,
    "shapes": [o.shape for o in scene.objects],
  }


def _procedural_flow(scene, clip: Clip, t: int, depth: np.ndarray, seg: np.ndarray):
  """(flow, valid) from frame t to t + 1 of the rendered depth / labels: every pixel moves by its object's SE(3)."""
  return forward_flow(
    depth[t],
    seg[t],
    depth[t + 1],
    seg[t + 1],
    scene.K,
    scene.camera_poses[t],
    scene.camera_poses[t + 1],
    clip.motions(t, t + 1),
  )


def generate_clip(
  seed: int, cfg: SyntheticConfig = SyntheticConfig(), family: str = "procedural", name: str | None = None
) -> Clip:
  if family not in CLIP_FAMILIES:
    raise ValueError(f"unknown clip family {family!r}; known: {CLIP_FAMILIES}")
  if family == "procedural":
    scene = sample_scene(seed, cfg)
    renderer, meta = SceneRenderer(scene), _procedural_meta(scene, name)
  else:
    # Imported here: MuJoCo loads only when a physics family is asked for.
    from data_pipeline.synthetic.families import sample_physics_scene
    from data_pipeline.synthetic.physics_clip import PhysicsRenderer, physics_flow, physics_meta

    scene = sample_physics_scene(seed, family, cfg)
    renderer, meta = PhysicsRenderer(scene), physics_meta(scene, name)
  frames = [renderer.render(t) for t in range(cfg.frames)]
  rgb, depth, seg = (np.stack(x) for x in zip(*frames))
  labels = scene.labels
  object_poses = (  # a deformable clip may have no rigid object at all
    np.stack([scene.object_poses(t) for t in range(cfg.frames)]) if len(labels) else np.zeros((cfg.frames, 0, 4, 4))
  )
  clip = Clip(
    rgb=rgb,
    depth=depth,
    seg=seg,
    K=scene.K,
    poses=scene.camera_poses,
    object_poses=object_poses,
    object_labels=labels,
    meta=meta,
  )
  if family == "procedural":
    flows = [_procedural_flow(scene, clip, t, depth, seg) for t in range(cfg.frames - 1)]
  else:
    flows = [physics_flow(scene, t, depth, seg) for t in range(cfg.frames - 1)]
  clip.flow = np.stack([f for f, _ in flows])
  clip.flow_valid = np.stack([v for _, v in flows])
  return clip
