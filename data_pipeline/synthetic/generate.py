"""generate_clip(seed, cfg): a SyntheticScene rendered into a Clip with exact ground truth."""

from __future__ import annotations

import numpy as np

from data_pipeline.clip_format import Clip
from data_pipeline.synthetic.config import SyntheticConfig
from data_pipeline.synthetic.flow import forward_flow
from data_pipeline.synthetic.render import SceneRenderer
from data_pipeline.synthetic.scene import sample_scene


def generate_clip(seed: int, cfg: SyntheticConfig = SyntheticConfig(), name: str | None = None) -> Clip:
  scene = sample_scene(seed, cfg)
  renderer = SceneRenderer(scene)
  frames = [renderer.render(t) for t in range(cfg.frames)]
  rgb, depth, seg = (np.stack(x) for x in zip(*frames))
  object_poses = np.stack([scene.object_poses(t) for t in range(cfg.frames)])
  clip = Clip(
    rgb=rgb,
    depth=depth,
    seg=seg,
    K=scene.K,
    poses=scene.camera_poses,
    object_poses=object_poses,
    object_labels=scene.labels,
    meta={
      "name": name or f"synthetic_{seed:06d}",
      "source": "synthetic",
      "seed": int(seed),
      "trajectory": scene.trajectory,
      "shapes": [o.shape for o in scene.objects],
    },
  )
  flows, valids = [], []
  for t in range(cfg.frames - 1):
    f, v = forward_flow(
      depth[t],
      seg[t],
      depth[t + 1],
      seg[t + 1],
      scene.K,
      scene.camera_poses[t],
      scene.camera_poses[t + 1],
      clip.motions(t, t + 1),
    )
    flows.append(f)
    valids.append(v)
  clip.flow, clip.flow_valid = np.stack(flows), np.stack(valids)
  return clip
