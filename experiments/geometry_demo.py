"""The geometrizer Gamma and the scene memory mu on one synthetic clip, as a picture.

    python -m experiments.geometry_demo [--out runs/geometry_demo.png] [--seed 3] [--size 256]
        [--t0 0 --t1 3] [--withhold LABEL]

Row 1 (Gamma from frame t0 only): source RGB (t0), target RGB (t1), sparse target depth
(black: invalid), depth validity with invalid 16x16 patches hatched, flow t0 -> t1 on the
source grid (colour wheel: hue = direction, brightness = magnitude; black: no flow).
Row 2 (mu): the memory after frames 0..t0 (picture from the target camera: surfaces in label
colours, unobserved space dark grey), its sparse depth for t1, and the recall gained over
the single frame. --withhold drops one object's motion (partial motion: no flow or depth
there). Depth and labels are the synthetic renderer's, as a real pipeline would pass them.
"""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags, logging  # noqa: E402
from matplotlib.colors import hsv_to_rgb  # noqa: E402

from data_pipeline.synthetic import SyntheticConfig, generate_clip  # noqa: E402
from geometry import SceneMemory, geometrize  # noqa: E402

_OUT = flags.DEFINE_string("out", "runs/geometry_demo.png", "PNG to write.")
_SEED = flags.DEFINE_integer("seed", 3, "Synthetic clip seed.")
_SIZE = flags.DEFINE_integer("size", 256, "Resolution.")
_T0 = flags.DEFINE_integer("t0", 2, "Source frame (the memory integrates frames 0..t0).")
_T1 = flags.DEFINE_integer("t1", 5, "Target frame.")
_WITHHOLD = flags.DEFINE_integer("withhold", None, "Label whose motion is not given (partial motion).")
_PATCH = 16


def flow_to_rgb(flow: np.ndarray, valid: np.ndarray) -> np.ndarray:
  mag = np.linalg.norm(flow, axis=-1)
  scale = max(float(np.percentile(mag[valid], 99)) if valid.any() else 1.0, 1e-6)
  hsv = np.stack(
    [(np.arctan2(flow[..., 1], flow[..., 0]) / (2 * np.pi)) % 1.0, np.ones_like(mag), np.clip(mag / scale, 0, 1)], -1
  )
  return np.where(valid[..., None], hsv_to_rgb(hsv), 0.0)


def depth_to_rgb(depth: np.ndarray, valid: np.ndarray, lo: float, hi: float) -> np.ndarray:
  x = np.clip((1 / np.maximum(depth, 1e-6) - 1 / hi) / (1 / lo - 1 / hi), 0, 1)  # disparity
  return np.where(valid[..., None], plt.get_cmap("magma")(x)[..., :3], 0.0)


def validity_picture(cond) -> np.ndarray:
  img = np.where(cond.depth_valid[..., None], [0.2, 0.8, 0.3], [0.85, 0.2, 0.2]).astype(np.float64)
  bad = ~np.kron(cond.patch_valid(_PATCH), np.ones((_PATCH, _PATCH), bool))
  rows, cols = np.indices(bad.shape)
  hatch = bad & ((rows + cols) % 8 < 2)
  img[hatch] *= 0.4
  return img


def main(argv):
  del argv
  t0, t1 = _T0.value, _T1.value
  clip = generate_clip(_SEED.value, SyntheticConfig(size=_SIZE.value, frames=max(t0, t1) + 1))
  motions = clip.motions(t0, t1)
  if _WITHHOLD.value is not None:
    motions.pop(_WITHHOLD.value, None)
  cond = geometrize(clip.depth[t0], clip.K, clip.poses[t0], clip.poses[t1], clip.seg[t0], motions)
  memory = SceneMemory()
  for t in range(t0 + 1):
    memory.integrate(clip.depth[t], clip.K, clip.poses[t], clip.seg[t], None if t == 0 else clip.motions(t - 1, t))
  mem_cond = memory.geometrize(clip.poses[t1], motions)
  finite = clip.depth[t0][np.isfinite(clip.depth[t0]) & (clip.depth[t0] > 0)]
  lo, hi = float(np.percentile(finite, 1)), float(np.percentile(finite, 99))

  fig, axes = plt.subplots(2, 5, figsize=(20, 8.4))
  panels = [
    (clip.rgb[t0], f"source RGB (frame {t0})"),
    (clip.rgb[t1], f"target RGB (frame {t1})"),
    (depth_to_rgb(cond.depth, cond.depth_valid, lo, hi), f"sparse target depth ({cond.depth_valid.mean():.0%} valid)"),
    (
      validity_picture(cond),
      f"depth validity (hatched: invalid {_PATCH}px patches, {cond.patch_valid(_PATCH).mean():.0%} valid)",
    ),
    (flow_to_rgb(cond.flow, cond.flow_valid), f"flow {t0}->{t1} ({cond.flow_valid.mean():.0%} defined)"),
    (memory.render_picture(clip.poses[t1]), f"memory mu after frames 0..{t0}, seen from frame {t1}"),
    (
      depth_to_rgb(mem_cond.depth, mem_cond.depth_valid, lo, hi),
      f"sparse depth from the memory ({mem_cond.depth_valid.mean():.0%} valid)",
    ),
    (
      np.where(
        (mem_cond.depth_valid & ~cond.depth_valid)[..., None],
        [0.3, 0.6, 1.0],
        np.where(cond.depth_valid[..., None], [0.5, 0.5, 0.5], [0.0, 0.0, 0.0]),
      ),
      "blue: valid only thanks to earlier frames",
    ),
    (memory.render_picture(), f"memory from its last camera (frame {t0})"),
    (np.eye(1), ""),
  ]
  for ax, (img, title) in zip(axes.ravel(), panels):
    ax.imshow(np.clip(img, 0, 1))
    ax.set_title(title, fontsize=9)
    ax.axis("off")
  axes.ravel()[-1].set_visible(False)
  withheld = f", motion of label {_WITHHOLD.value} withheld" if _WITHHOLD.value is not None else ""
  fig.suptitle(f"Gamma and mu, synthetic clip {_SEED.value} ({clip.meta['trajectory']} camera{withheld})")
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(_OUT.value)), exist_ok=True)
  fig.savefig(_OUT.value, dpi=80)
  logging.info("wrote %s", _OUT.value)
  print(
    f"wrote {_OUT.value}: {cond.depth_valid.mean():.1%} sparse depth valid (single frame), "
    f"{mem_cond.depth_valid.mean():.1%} from the memory, {cond.flow_valid.mean():.1%} flow defined"
  )


if __name__ == "__main__":
  app.run(main)
