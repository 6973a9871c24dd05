"""The table of target-RGB settings (README "Target RGB from the geometry"): per benchmark case,
each row's PSNR, LPIPS, covisible / disoccluded PSNR and teacher-forced diagnostics, beside
the references (copy_source, warp_bgfill, the RGB codec's ceiling), and one picture.

    python -m experiments.rgb_rows --row paper=runs/quickstart/eval_rows/paper ... \
        --ref copy_source=runs/quickstart/eval_copy_source --ref warp_bgfill=... \
        --ref codec_ceiling=... --out runs/quickstart/rgb_rows

Each --row / --ref is an `experiments.evaluate --out` folder (aggregate.json; predictions/ for
the picture). Writes rows.json, rows.md (the table) and rows.png: for the first items of
each case, the source, every row's prediction and the target. `make quickstart-rows` runs
the evaluations and this.
"""

from __future__ import annotations

import json
import os

import numpy as np
from absl import app, flags

from experiments import cli

ROW = flags.DEFINE_multi_string("row", [], "NAME=EVAL_DIR of a p3sim setting, in table order.")
REF = flags.DEFINE_multi_string("ref", [], "NAME=EVAL_DIR of a reference (copy_source, warp_bgfill, codec_ceiling).")
OUT = flags.DEFINE_string("out", "runs/quickstart/rgb_rows", "Output folder.")
ITEMS = flags.DEFINE_integer("items", 1, "Items per case in rows.png.")

COLUMNS = ("psnr", "lpips", "covisible_psnr", "disoccluded_psnr")
DIAGNOSTICS = ("tf_rgb_nll", "tf_rgb_acc", "tf_rgb_disoccluded_nll", "copy_rgb_disoccluded_nll")


def _named(specs: list[str]) -> list[tuple[str, str]]:
  out = []
  for s in specs:
    name, sep, path = s.partition("=")
    if not sep or not name or not path:
      raise ValueError(f"expected NAME=EVAL_DIR, got {s!r}")
    if not os.path.isfile(os.path.join(path, "aggregate.json")):
      raise ValueError(f"{path}: no aggregate.json (run experiments.evaluate --out {path} first)")
    out.append((name, path))
  return out


def load(path: str) -> dict:
  with open(os.path.join(path, "aggregate.json")) as f:
    return json.load(f)


def table(rows: list[tuple[str, dict]]) -> dict:
  """{case: {row: {column: value}}} over every case of the first aggregate (and "all")."""
  cases = ["all"] + sorted((rows[0][1].get("by_group") or {}).keys())
  out = {}
  for case in cases:
    out[case] = {}
    for name, agg in rows:
      src = agg if case == "all" else (agg.get("by_group") or {}).get(case, {})
      out[case][name] = {k: src.get(k) for k in COLUMNS + DIAGNOSTICS if src.get(k) is not None}
  return out


def markdown(t: dict) -> str:
  cols = COLUMNS + DIAGNOSTICS
  lines = []
  for case, rows in t.items():
    lines += [f"\n**{case}**\n", "| row | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
      cells = [f"{r[c]:.3f}" if c in r else "-" for c in cols]
      lines.append(f"| {name} | " + " | ".join(cells) + " |")
  return "\n".join(lines) + "\n"


def _prediction_images(path: str) -> dict[str, str]:
  root = os.path.join(path, "predictions")
  out = {}
  for d, _, files in os.walk(root):
    for f in files:
      if f.endswith(".png"):
        out[os.path.relpath(os.path.join(d, f), root)] = os.path.join(d, f)
  return out


def write_png(rows: list[tuple[str, str]], path: str, per_case: int) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from p3sim_jax.eval.image_io import read_rgb

  images = [(name, _prediction_images(p)) for name, p in rows]
  common = sorted(set.intersection(*(set(i) for _, i in images))) if images else []
  picked, seen = [], {}
  for key in common:
    case = key.split(os.sep)[0]
    if seen.get(case, 0) < per_case:
      picked.append(key)
      seen[case] = seen.get(case, 0) + 1
  if not picked:
    return
  fig, axes = plt.subplots(len(picked), len(images), figsize=(2.2 * len(images), 2.3 * len(picked)), squeeze=False)
  for i, key in enumerate(picked):
    for j, (name, imgs) in enumerate(images):
      ax = axes[i, j]
      ax.imshow(np.clip(read_rgb(imgs[key]), 0, 1))
      ax.set_xticks([])
      ax.set_yticks([])
      if i == 0:
        ax.set_title(name, fontsize=8)
      if j == 0:
        ax.set_ylabel(key.split(os.sep)[0], fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)


def main(_):
  rows, refs = _named(ROW.value), _named(REF.value)
  if not rows:
    raise app.UsageError("give at least one --row NAME=EVAL_DIR")
  aggs = [(n, load(p)) for n, p in rows + refs]
  t = table(aggs)
  os.makedirs(OUT.value, exist_ok=True)
  with open(os.path.join(OUT.value, "rows.json"), "w") as f:
    json.dump(t, f, indent=1, sort_keys=True)
  md = markdown(t)
  with open(os.path.join(OUT.value, "rows.md"), "w") as f:
    f.write(md)
  # The picture: the references' predictions beside the rows' (the codec ceiling's too).
  write_png(rows + refs, os.path.join(OUT.value, "rows.png"), ITEMS.value)
  print(md)
  print(json.dumps({"out": OUT.value, "rows": [n for n, _ in rows], "refs": [n for n, _ in refs]}))


if __name__ == "__main__":
  cli.run(main)
