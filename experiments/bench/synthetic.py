"""Synthetic-world generation speed: frames/s at 128 and 256, with a breakdown.

    python -m experiments.bench.synthetic [--clips 6] [--sizes 128,256] [--families procedural,collision,...]

Run it pinned to one core for the per-core figure:
    LP_NUM_THREADS=1 taskset -c 0 python -m experiments.bench.synthetic
(LP_NUM_THREADS caps llvmpipe's rasteriser threads.) Medians over clips; the last
stdout line is one JSON object {"frames_per_s_<size>": ..., "breakdown_<size>": {...}}.
"""

from __future__ import annotations

import json
import time

import numpy as np
from absl import app, flags

from data_pipeline.synthetic import SyntheticConfig
from data_pipeline.synthetic.flow import forward_flow
from data_pipeline.synthetic.render import SceneRenderer
from data_pipeline.synthetic.scene import sample_scene

_CLIPS = flags.DEFINE_integer("clips", 6, "Clips per size (after one warm-up clip).")
_SIZES = flags.DEFINE_list("sizes", ["128", "256"], "Resolutions.")
_FRAMES = flags.DEFINE_integer("frames", 8, "Frames per clip.")
_FAMILIES = flags.DEFINE_list("families", ["procedural"], "Clip families: procedural and/or the MuJoCo ones.")


def _time_physics_clip(seed: int, family: str, cfg: SyntheticConfig) -> dict[str, float]:
  from data_pipeline.synthetic.families import sample_physics_scene
  from data_pipeline.synthetic.physics_clip import PhysicsRenderer, physics_flow

  t0 = time.perf_counter()
  scene = sample_physics_scene(seed, family, cfg)  # includes the MuJoCo simulation
  t1 = time.perf_counter()
  renderer = PhysicsRenderer(scene)
  t2 = time.perf_counter()
  frames = [renderer.render(t) for t in range(cfg.frames)]
  t3 = time.perf_counter()
  depth, seg = np.stack([f[1] for f in frames]), np.stack([f[2] for f in frames])
  for t in range(cfg.frames - 1):
    physics_flow(scene, t, depth, seg)
  t4 = time.perf_counter()
  return {"scene+physics": t1 - t0, "gl_setup": t2 - t1, "render": t3 - t2, "flow": t4 - t3, "total": t4 - t0}


def _time_clip(seed: int, cfg: SyntheticConfig) -> dict[str, float]:
  t0 = time.perf_counter()
  scene = sample_scene(seed, cfg)
  t1 = time.perf_counter()
  renderer = SceneRenderer(scene)
  t2 = time.perf_counter()
  frames = [renderer.render(t) for t in range(cfg.frames)]
  t3 = time.perf_counter()
  for t in range(cfg.frames - 1):
    motions = {0: np.eye(4)}
    for o in scene.objects:
      motions[o.label] = o.pose(t + 1) @ np.linalg.inv(o.pose(t))
    forward_flow(
      frames[t][1],
      frames[t][2],
      frames[t + 1][1],
      frames[t + 1][2],
      scene.K,
      scene.camera_poses[t],
      scene.camera_poses[t + 1],
      motions,
    )
  t4 = time.perf_counter()
  return {"scene": t1 - t0, "gl_setup": t2 - t1, "render": t3 - t2, "flow": t4 - t3, "total": t4 - t0}


def main(argv):
  del argv
  result = {}
  for family in _FAMILIES.value:
    for size in map(int, _SIZES.value):
      cfg = SyntheticConfig(size=size, frames=_FRAMES.value)
      timer = _time_clip if family == "procedural" else lambda seed, c, f=family: _time_physics_clip(seed, f, c)
      timer(0, cfg)  # warm-up: GL context and shader compilation
      runs = [timer(seed, cfg) for seed in range(1, _CLIPS.value + 1)]
      med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
      fps = cfg.frames / med["total"]
      print(
        f"{family} {size}x{size}: {fps:.1f} frames/s (median of {len(runs)} clips of {cfg.frames} frames); "
        + ", ".join(f"{k} {1e3 * v / cfg.frames:.1f} ms/frame" for k, v in med.items() if k != "total")
      )
      prefix = "" if family == "procedural" else f"{family}_"
      result[f"{prefix}frames_per_s_{size}"] = round(fps, 2)
      result[f"{prefix}breakdown_ms_per_frame_{size}"] = {k: round(1e3 * v / cfg.frames, 2) for k, v in med.items()}
  print(json.dumps(result))


if __name__ == "__main__":
  app.run(main)
