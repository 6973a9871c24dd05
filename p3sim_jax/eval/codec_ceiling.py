"""An RGB codec's ceiling on frames: PSNR and LPIPS of decode(encode(x)).

No prediction that passes through a codec can beat the codec on the pixels it decodes to, so
this bounds every Psi score (experiments.bench.codec_ceiling, experiments.bench.texture_statistics).
"""

from __future__ import annotations

import numpy as np

from p3sim_jax.eval.image_metrics import psnr


def reconstruct(codec, frames: np.ndarray, batch: int = 16) -> np.ndarray:
  """decode(encode(frames)) clipped to [0, 1], in batches of `batch` frames."""
  rec = [np.asarray(codec.decode(codec.encode(frames[i : i + batch]))) for i in range(0, len(frames), batch)]
  return np.clip(np.concatenate(rec), 0.0, 1.0)


def ceiling(codec, frames: np.ndarray, lpips) -> dict:
  """Mean PSNR and LPIPS of the codec's reconstructions of `frames` (N, H, W, 3) in [0, 1]."""
  frames = np.asarray(frames, np.float32)
  if frames.ndim != 4 or frames.shape[-1] != 3 or not len(frames):
    raise ValueError(f"frames must be (N, H, W, 3) with N > 0, got {frames.shape}")
  rec = reconstruct(codec, frames)
  p = [float(psnr(r, f)) for r, f in zip(rec, frames)]
  lp = [float(lpips(r, f)) for r, f in zip(rec, frames)]
  return dict(psnr=float(np.mean(p)), lpips=float(np.mean(lp)), frames=len(frames))
