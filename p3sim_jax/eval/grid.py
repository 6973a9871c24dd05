"""A picture of a run: source | prediction | target (| disoccluded pixels) per item."""

from __future__ import annotations

import os

import numpy as np


def write_grid(path: str, benchmark, records: list[dict], predictions_dir: str) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from p3sim_jax.eval.image_io import read_rgb

  rows = []
  for r in records:
    item = benchmark.load(r["name"])
    pred = read_rgb(os.path.join(predictions_dir, r["prediction"]))
    panels = [("source", item.inputs.source_rgb[0]), ("prediction", pred), ("target", item.target_rgb)]
    if "disoccluded" in item.regions:
      over = item.target_rgb * 0.35
      over[item.regions["disoccluded"]] = [1.0, 0.2, 0.2]
      panels.append(("disoccluded (red)", over))
    rows.append((r, panels))
  ncol = max(len(p) for _, p in rows)
  fig, axes = plt.subplots(len(rows), ncol, figsize=(2.6 * ncol, 2.8 * len(rows)), squeeze=False)
  for i, (r, panels) in enumerate(rows):
    for j in range(ncol):
      ax = axes[i, j]
      ax.axis("off")
      if j < len(panels):
        ax.imshow(np.clip(panels[j][1], 0, 1))
        title = panels[j][0]
        if j == 1:
          m = r["metrics"]
          title += f"\nPSNR {m['psnr']:.2f}  LPIPS {m['lpips']:.3f}"
        if j == 0:
          title = f"{r['name']}\n{title}"
        ax.set_title(title, fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
