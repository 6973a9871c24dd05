"""PNG figures for tokenizer runs: reconstruction grids and training curves."""

from __future__ import annotations

import numpy as np


def flow_to_rgb(flow: np.ndarray, max_mag: float | None = None) -> np.ndarray:
  """(..., H, W, 2) flow -> (..., H, W, 3) colours: hue = direction, saturation = magnitude."""
  import matplotlib.colors as mcolors

  mag = np.linalg.norm(flow, axis=-1)
  max_mag = max_mag or max(float(np.percentile(mag, 99)), 1e-6)
  hue = (np.arctan2(flow[..., 1], flow[..., 0]) / (2 * np.pi)) % 1.0
  hsv = np.stack([hue, np.clip(mag / max_mag, 0, 1), np.ones_like(hue)], -1)
  return mcolors.hsv_to_rgb(hsv)


def to_display(modality: str, x: np.ndarray, ref: np.ndarray | None = None) -> np.ndarray:
  """Frames (N, H, W, C) in user units -> (N, H, W, 3) in [0, 1] for a figure."""
  import matplotlib

  if modality == "rgb":
    return np.clip(x, 0, 1)
  if modality == "depth":
    disp = np.where(x[..., 0] > 0, 1.0 / np.maximum(x[..., 0], 1e-6), 0.0)
    ref_disp = disp if ref is None else np.where(ref[..., 0] > 0, 1 / np.maximum(ref[..., 0], 1e-6), 0)
    return matplotlib.colormaps["turbo"](np.clip(disp / max(ref_disp.max(), 1e-6), 0, 1))[..., :3]
  ref_mag = np.linalg.norm(ref if ref is not None else x, axis=-1)
  return flow_to_rgb(x, max(float(np.percentile(ref_mag, 99)), 1e-6))


def save_reconstruction_grid(path: str, modality: str, rows: dict[str, np.ndarray], title: str = "") -> None:
  """rows: {"input": (N,H,W,C), "full": ..., "coarse only": ...} -> one PNG, a row each."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  ref = rows[next(iter(rows))]
  n = ref.shape[0]
  fig, axes = plt.subplots(len(rows), n, figsize=(2.2 * n, 2.3 * len(rows)), squeeze=False)
  for r, (name, frames) in enumerate(rows.items()):
    disp = to_display(modality, frames, ref)
    for i in range(n):
      ax = axes[r, i]
      ax.imshow(disp[i], interpolation="nearest")
      ax.set_xticks([]), ax.set_yticks([])
      if i == 0:
        ax.set_ylabel(name)
  if title:
    fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def save_curves(path: str, history: list[dict], keys_train=("loss/total", "loss/recon"), keys_eval=()) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, 1 + bool(keys_eval), figsize=(10 if keys_eval else 5, 3.5), squeeze=False)
  tr = [h for h in history if h.get("split") == "train"]
  ev = [h for h in history if h.get("split") == "heldout"]
  for k in keys_train:
    pts = [(h["step"], h[k]) for h in tr if k in h]
    if pts:
      axes[0, 0].plot(*zip(*pts), label=k)
  axes[0, 0].set_yscale("log"), axes[0, 0].set_xlabel("step"), axes[0, 0].legend(fontsize=8)
  for k in keys_eval:
    pts = [(h["step"], h[k]) for h in ev if k in h]
    if pts:
      axes[0, 1].plot(*zip(*pts), "o-", label=k)
  if keys_eval:
    axes[0, 1].set_xlabel("step"), axes[0, 1].legend(fontsize=8), axes[0, 1].set_title("held-out")
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)
