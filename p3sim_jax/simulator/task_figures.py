"""Pictures of any simulator task: a grid of titled panels (PNG) and an animation (GIF).

    panel_grid([("step 1", [("input", rgb), ("flow given", flow_tile), ...]), ...], "strip.png")
    write_animation([frame_0, frame_1, ...], "rollout.gif")

Tiles are (H, W, 3) float in [0, 1] or None (a blank tile); rows may differ in length.
`depth_tile` / `flow_tile` / `labels_tile` colour depth, flow and labels the way the
rollout strips do (figures.py), with an optional mask overlay (e.g. the given-motion region).
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from p3sim_jax.simulator.figures import depth_image, flow_image

_PALETTE = np.array(
  [[0.15, 0.15, 0.15], [0.9, 0.35, 0.3], [0.3, 0.65, 0.9], [0.95, 0.75, 0.25], [0.45, 0.8, 0.45], [0.75, 0.45, 0.85]]
)


def depth_tile(depth, valid=None, lo=None, hi=None):
  return depth_image(np.asarray(depth, np.float32), valid, lo, hi)


def flow_tile(flow, valid=None, max_norm=None):
  valid = np.ones(np.shape(flow)[:2], bool) if valid is None else np.asarray(valid, bool)
  return flow_image(np.asarray(flow, np.float32), valid, max_norm)


def labels_tile(seg):
  seg = np.asarray(seg)
  return _PALETTE[np.where(seg > 0, (seg - 1) % (len(_PALETTE) - 1) + 1, 0)].astype(np.float32)


def outline(image, mask, colour=(1.0, 0.1, 0.8)):
  """The image with the boundary of `mask` drawn in `colour`."""
  mask = np.asarray(mask, bool)
  edge = mask & ~(np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1))
  out = np.array(image, np.float32, copy=True)
  out[edge] = colour
  return out


def _to_uint8(tile, h, w):
  if tile is None:
    return np.full((h, w, 3), 255, np.uint8)
  return (np.clip(np.asarray(tile, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


def panel_grid(rows, path: str, scale: int = 2) -> str:
  """rows: [(row label, [(title, tile), ...]), ...] -> PNG at `path`."""
  if not rows or not any(tiles for _, tiles in rows):
    raise ValueError("panel_grid: no tiles")
  first = next(t for _, tiles in rows for _, t in tiles if t is not None)
  h, w = np.shape(first)[:2]
  tw, th, head, pad = w * scale, h * scale, 12, 3
  ncol = max(len(tiles) for _, tiles in rows)
  canvas = Image.new("RGB", (ncol * (tw + pad) + pad, len(rows) * (th + 2 * head + pad) + pad), "white")
  draw = ImageDraw.Draw(canvas)
  for r, (label, tiles) in enumerate(rows):
    y = pad + r * (th + 2 * head + pad)
    draw.text((pad, y), str(label), fill=(0, 0, 0))
    for c, (title, tile) in enumerate(tiles):
      x = pad + c * (tw + pad)
      draw.text((x + 1, y + head), str(title)[: max(4, tw // 6)], fill=(60, 60, 60))
      img = Image.fromarray(_to_uint8(tile, h, w)).resize((tw, th), Image.NEAREST)
      canvas.paste(img, (x, y + 2 * head))
  canvas.save(path)
  return path


def write_animation(frames, path: str, fps: float = 2.0, scale: int = 2) -> str:
  """(H, W, 3) frames -> an animated GIF (imageio), each frame scaled up `scale` times."""
  import imageio.v2 as imageio

  if not len(frames):
    raise ValueError("write_animation: no frames")
  big = [np.repeat(np.repeat(_to_uint8(f, *np.shape(f)[:2]), scale, 0), scale, 1) for f in frames]
  imageio.mimsave(path, big, duration=1.0 / fps, loop=0)
  return path
