"""Random but valid clips: a cheap clip source for benchmarks and tests.

Smooth-ish random images (a sinusoid per frame and channel plus noise, so that codes vary
across patches), random depth and flow, identity poses; nothing is rendered, so a clip costs
a few milliseconds. The clips pass `clip_format.validate` and go through preprocessing like
any other (experiments/bench/faults.py builds its token store from them).

  write_random_clips(root, 8)   # root/clip_000 ... clip_007, 5, 6, 7, 5, ... frames
"""

from __future__ import annotations

import numpy as np

from data_pipeline.clip_format import Clip, save_clip


def random_clip(seed: int, size: int = 64, frames: int = 6, depth: bool = True, flow: bool = True) -> Clip:
  """One random clip, a function of its arguments (meta: source "synthetic", the seed)."""
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[0:size, 0:size] / size
  phase = rng.random((frames, 1, 1, 3)) * 6.28
  rgb = 0.5 + 0.5 * np.sin(6 * xx[None, ..., None] + 4 * yy[None, ..., None] + phase)
  rgb = np.clip(rgb + 0.1 * rng.random((frames, size, size, 3)), 0, 1).astype(np.float32)
  k = np.array([[size, 0, size / 2], [0, size, size / 2], [0, 0, 1.0]])
  return Clip(
    rgb=rgb,
    K=k,
    poses=np.tile(np.eye(4), (frames, 1, 1)),
    depth=(1 + 3 * rng.random((frames, size, size))).astype(np.float32) if depth else None,
    flow=(4 * rng.normal(size=(frames - 1, size, size, 2))).astype(np.float32) if flow else None,
    flow_valid=(rng.random((frames - 1, size, size)) > 0.1) if flow else None,
    meta={"source": "synthetic", "seed": seed},
  )


def write_random_clips(root: str, n: int, size: int = 64, frames=(5, 6, 7)) -> list[str]:
  """Saves clips 0..n-1 (seed i, frames[i % len(frames)] frames) as root/clip_{i:03d}; returns their paths."""
  paths = []
  for i in range(n):
    p = f"{root}/clip_{i:03d}"
    save_clip(random_clip(i, size, frames[i % len(frames)]), p)
    paths.append(p)
  return paths
