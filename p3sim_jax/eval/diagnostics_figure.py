"""The diagnostics table as a picture: per group, NLL (model, copy prior, chance) and accuracy
(model, copy prior, codec reproduce rate) for every modality x split row."""

from __future__ import annotations

import io
import os

import numpy as np


def write_diagnostics_png(tables: dict[str, dict], path: str, title: str = "") -> str:
  """tables: {group: {modality: {split: row}}} (p3sim_jax.eval.diagnostics.Tally.table) -> PNG at path."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  groups = [g for g, t in tables.items() if t]
  if not groups:
    raise ValueError("nothing to plot: every table is empty")
  most = max(sum(len(s) for s in tables[g].values()) for g in groups)
  fig, axes = plt.subplots(len(groups), 2, figsize=(max(13.0, 2.0 * most), 3.6 * len(groups)), squeeze=False)
  panels = (
    ("NLL per value token (nats)", (("model_nll", "Psi"), ("copy_nll", "copy prior"), ("chance_nll", "chance"))),
    (
      "top-1 accuracy",
      (("model_acc", "Psi"), ("copy_acc", "copy prior"), ("codec_reproduce", "codec reproduces")),
    ),
  )
  colours = ("tab:blue", "tab:orange", "tab:gray")
  for gi, group in enumerate(groups):
    rows = [(m, s, r) for m, splits in tables[group].items() for s, r in splits.items()]
    labels = [f"{m}\n{s}\n({r['tokens']})" for m, s, r in rows]
    x = np.arange(len(rows))
    for pi, (ylabel, series) in enumerate(panels):
      ax = axes[gi, pi]
      w = 0.8 / len(series)
      for k, (col, name) in enumerate(series):
        vals = [r[col] for _, _, r in rows]
        ax.bar(x + (k - (len(series) - 1) / 2) * w, vals, w, label=name, color=colours[k])
      ax.set_xticks(x, labels, fontsize=7)
      ax.set_ylabel(ylabel)
      ax.set_title(f"{group}: {ylabel}", fontsize=10)
      top = 1.0 if pi == 1 else max(max(r[c] for _, _, r in rows) for c, _ in series)
      ax.set_ylim(0, 1.18 * top)  # headroom for the legend
      ax.legend(fontsize=7, ncol=len(series), loc="upper center")
      ax.grid(axis="y", alpha=0.3)
  if title:
    fig.suptitle(title, fontsize=10)
  fig.tight_layout()
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=100)
  plt.close(fig)
  tmp = f"{path}.tmp"
  with open(tmp, "wb") as f:
    f.write(buf.getvalue())
  os.replace(tmp, path)
  return path
