"""The table of target-RGB settings (docs/results.md §2): per benchmark case,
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


def write_png(rows: list[tuple[str, str]], path: str, per_case: int) -> str | None:
  """For the first `per_case` items of each case: source, every row's prediction, target."""
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.image_io import read_rgb
  from p3sim_jax.eval.runner import prediction_folder
  from p3sim_jax.eval.synthetic import SyntheticBenchmark

  with open(os.path.join(rows[0][1], "run.json")) as f:
    run = json.load(f)
  bench = SyntheticBenchmark(run["data"], load_clip, tuple(run["target_frames"]))
  dirs = [(name, prediction_folder(p)) for name, p in rows]
  picked, seen = [], {}
  for item in bench.item_names():
    case = item.split("/")[0]
    files = [os.path.join(d, bench.prediction_file(item)) for _, d in dirs]
    if seen.get(case, 0) < per_case and all(os.path.isfile(f) for f in files):
      picked.append((item, files))
      seen[case] = seen.get(case, 0) + 1
  if not picked:
    return None
  cols = ["source"] + [n for n, _ in dirs] + ["target"]
  fig, axes = plt.subplots(len(picked), len(cols), figsize=(1.9 * len(cols), 2.0 * len(picked)), squeeze=False)
  for i, (item, files) in enumerate(picked):
    ev = bench.load(item)
    tiles = [ev.inputs.source_rgb[0]] + [read_rgb(f) for f in files] + [ev.target_rgb]
    for j, tile in enumerate(tiles):
      ax = axes[i, j]
      ax.imshow(np.clip(tile, 0, 1))
      ax.set_xticks([])
      ax.set_yticks([])
      if i == 0:
        ax.set_title(cols[j], fontsize=8)
      if j == 0:
        ax.set_ylabel(item.split("/")[0], fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)
  return path


def main(_):
  FLAGS = flags.FLAGS
  rows, refs = _named(FLAGS.row), _named(FLAGS.ref)
  if not rows:
    raise app.UsageError("give at least one --row NAME=EVAL_DIR")
  aggs = [(n, load(p)) for n, p in rows + refs]
  t = table(aggs)
  os.makedirs(FLAGS.out, exist_ok=True)
  with open(os.path.join(FLAGS.out, "rows.json"), "w") as f:
    json.dump(t, f, indent=1, sort_keys=True)
  md = markdown(t)
  with open(os.path.join(FLAGS.out, "rows.md"), "w") as f:
    f.write(md)
  # The picture: the references' predictions beside the rows' (the codec ceiling's too).
  png = write_png(rows + refs, os.path.join(FLAGS.out, "rows.png"), FLAGS.items)
  if png:
    print(f"wrote {png}")
  print(md)
  print(json.dumps({"out": FLAGS.out, "rows": [n for n, _ in rows], "refs": [n for n, _ in refs]}))


if __name__ == "__main__":
  # Flags only when run (importing an entry point changes nothing: docs/design.md §2).
  flags.DEFINE_multi_string("row", [], "NAME=EVAL_DIR of a p3sim setting, in table order.")
  flags.DEFINE_multi_string("ref", [], "NAME=EVAL_DIR of a reference (copy_source, warp_bgfill, codec_ceiling).")
  flags.DEFINE_string("out", "runs/quickstart/rgb_rows", "Output folder.")
  flags.DEFINE_integer("items", 1, "Items per case in rows.png.")
  cli.run(main)
