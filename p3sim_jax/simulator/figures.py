"""Pictures of a rollout: one row per step, columns
source | Gamma's sparse target depth | Gamma's flow | prediction | predicted depth | ground truth.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

COLUMNS = ("source", "sparse depth", "flow", "prediction", "pred. depth", "ground truth")


def depth_image(
  depth: np.ndarray, valid: np.ndarray | None = None, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
  """(H, W) z-depth -> (H, W, 3) in [0, 1]: near bright yellow, far dark blue, invalid black."""
  valid = (depth > 0) & np.isfinite(depth) if valid is None else valid & (depth > 0)
  if not valid.any():
    return np.zeros(depth.shape + (3,), np.float32)
  inv = np.where(valid, 1.0 / np.maximum(depth, 1e-6), 0.0)
  inv_lo = float(inv[valid].min()) if hi is None else 1.0 / hi  # far end
  inv_hi = float(inv[valid].max()) if lo is None else 1.0 / lo  # near end
  u = np.clip((inv - inv_lo) / max(inv_hi - inv_lo, 1e-9), 0, 1)
  rgb = np.stack([0.1 + 0.9 * u, 0.1 + 0.8 * u**1.5, 0.5 * (1 - u) + 0.1], -1)
  return np.where(valid[..., None], rgb, 0.0).astype(np.float32)


def flow_image(flow: np.ndarray, valid: np.ndarray, max_norm: float | None = None) -> np.ndarray:
  """(H, W, 2) flow -> colour wheel (hue = direction, saturation = magnitude), invalid black."""
  mag = np.linalg.norm(flow, axis=-1)
  scale = max_norm or max(float(mag[valid].max()) if valid.any() else 1.0, 1e-6)
  hue = (np.arctan2(flow[..., 1], flow[..., 0]) / (2 * np.pi)) % 1.0
  sat = np.clip(mag / scale, 0, 1)
  h6 = hue * 6
  i = np.floor(h6).astype(int) % 6
  f = h6 - np.floor(h6)
  p, q, t = 1 - sat, 1 - sat * f, 1 - sat * (1 - f)
  one = np.ones_like(sat)
  table = [(one, t, p), (q, one, p), (p, one, t), (p, q, one), (t, p, one), (one, p, q)]
  rgb = np.zeros(flow.shape[:2] + (3,))
  for k, (r, g, b) in enumerate(table):
    m = i == k
    rgb[m] = np.stack([r[m], g[m], b[m]], -1)
  return np.where(valid[..., None], rgb, 0.0).astype(np.float32)


def rollout_strip(rows: list[dict], path: str, scale: int = 2) -> str:
  """rows: per step {source, sparse_depth, sparse_valid, flow, flow_valid, prediction,
  pred_depth, target (may be None), label (str)} -> PNG at `path`. Rows with `rendered_rgb`
  (Gamma's target RGB, 0 where it renders nothing) get a "Gamma RGB" column after the flow."""
  if not rows:
    raise ValueError("rollout_strip: no rows")
  rendered = any(r.get("rendered_rgb") is not None for r in rows)
  columns = COLUMNS[:3] + ("Gamma RGB",) + COLUMNS[3:] if rendered else COLUMNS
  h, w = rows[0]["source"].shape[:2]
  all_d = np.concatenate([np.ravel(r["pred_depth"][r["pred_depth"] > 0]) for r in rows] + [np.ones(1)])
  lo, hi = float(np.percentile(all_d, 1)), float(np.percentile(all_d, 99))
  head, pad, gap = 14, 2, 4
  tw, th = w * scale, h * scale
  canvas = Image.new("RGB", (len(columns) * (tw + pad) + pad, head + len(rows) * (th + head + gap)), "white")
  draw = ImageDraw.Draw(canvas)
  for c, name in enumerate(columns):
    draw.text((pad + c * (tw + pad) + 2, 1), name, fill=(0, 0, 0))
  for r, row in enumerate(rows):
    y = head + r * (th + head + gap)
    draw.text((pad + 2, y), row.get("label", f"step {r + 1}"), fill=(0, 0, 0))
    tiles = [
      row["source"],
      depth_image(row["sparse_depth"], row["sparse_valid"], lo, hi),
      flow_image(row["flow"], row["flow_valid"]),
    ]
    if rendered:
      r_rgb = row.get("rendered_rgb")
      tiles.append(np.zeros((h, w, 3), np.float32) if r_rgb is None else r_rgb)
    tiles += [
      row["prediction"],
      depth_image(row["pred_depth"], None, lo, hi),
      row["target"] if row.get("target") is not None else np.zeros((h, w, 3), np.float32),
    ]
    for c, tile in enumerate(tiles):
      img = Image.fromarray((np.clip(tile, 0, 1) * 255 + 0.5).astype(np.uint8)).resize((tw, th), Image.NEAREST)
      canvas.paste(img, (pad + c * (tw + pad), y + head - 2))
  canvas.save(path)
  return path


def sample_strip(samples: np.ndarray, target: np.ndarray | None, path: str, psnrs=None, scale: int = 2) -> str:
  """(S, H, W, 3) samples of one step (then the ground truth) side by side -> PNG."""
  tiles = list(samples) + ([target] if target is not None else [])
  names = [f"sample {k}" + (f" {psnrs[k]:.1f} dB" if psnrs is not None else "") for k in range(len(samples))]
  names += ["ground truth"] if target is not None else []
  h, w = tiles[0].shape[:2]
  head, pad = 14, 2
  canvas = Image.new("RGB", (len(tiles) * (w * scale + pad) + pad, head + h * scale + pad), "white")
  draw = ImageDraw.Draw(canvas)
  for c, (tile, name) in enumerate(zip(tiles, names)):
    x = pad + c * (w * scale + pad)
    draw.text((x + 2, 1), name, fill=(0, 0, 0))
    img = Image.fromarray((np.clip(tile, 0, 1) * 255 + 0.5).astype(np.uint8)).resize(
      (w * scale, h * scale), Image.NEAREST
    )
    canvas.paste(img, (x, head))
  canvas.save(path)
  return path
