"""Small fixtures for tests (here and in other parts): fake clips, a tiny token store.

config = tiny_config(store)          # 64 px, 256 tokens, codebook 1000
build_tiny_store(clips_dir, store)   # 6 random clips -> reference codec -> store
"""

from __future__ import annotations

import numpy as np

from data_pipeline.clip_format import Clip, save_clip


def tiny_config(store: str = "", *, image_size: int = 64, length: int = 256, global_batch: int = 8):
  from ml_collections import ConfigDict

  from data_pipeline.config_sections import data_config, sequence_config

  c = ConfigDict()
  c.sequence = sequence_config(image_size=image_size, length=length, codebook_size=1000)
  c.data = data_config(store=store, global_batch=global_batch)
  c.data.worker_count = 0
  c.data.read_threads = 1
  return c


def fake_clip(seed: int, size: int = 64, frames: int = 6, depth: bool = True, flow: bool = True) -> Clip:
  """Random but valid clip: smooth-ish images so that codes vary across patches."""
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


def write_fake_clips(root: str, n: int, size: int = 64, frames=(5, 6, 7)) -> list[str]:
  paths = []
  for i in range(n):
    p = f"{root}/clip_{i:03d}"
    save_clip(fake_clip(i, size, frames[i % len(frames)]), p)
    paths.append(p)
  return paths


def reference_codecs(seq_cfg) -> dict:
  from data_pipeline.reference_codec import ReferenceCodec

  return {m: ReferenceCodec(m, s.n_codes, s.codebook_size, seq_cfg.patch_size) for m, s in seq_cfg.modalities.items()}


def build_tiny_store(clips_dir: str, store: str, n: int = 6, config=None):
  from data_pipeline.preprocess import preprocess

  config = config or tiny_config(store)
  write_fake_clips(clips_dir, n, config.sequence.image_size)
  return preprocess(clips_dir, store, reference_codecs(config.sequence), config.sequence)
