"""Disoccluded PSNR by distance to the nearest covisible pixel, per case, for one or more runs.

  python -m experiments.bench.disoccluded_bands --data runs/quickstart/eval_data \\
      --run best=runs/quickstart/rows/best --run warp_bgfill=runs/quickstart/rows/warp_bgfill

On the synthetic benchmark's items of known motion (nvs, object, joint), the disoccluded pixels
(p3sim_jax.eval.synthetic: not visible in the source by the true geometry) fall in bands of
0-2, 2-4, 4-8, 8-16 and > 16 px from the nearest covisible one (p3sim_jax.eval.disoccluded_bands);
each run's saved predictions (an experiments.evaluate --out folder) are scored per band, pooled
over a case's items. Prints a table; the last line is JSON; --out also writes bands.md / bands.json.
"""

from __future__ import annotations

import json
import os

from absl import app, flags

DATA = flags.DEFINE_string("data", None, "a synthetic benchmark folder (experiments.evaluate --data)", required=True)
RUNS = flags.DEFINE_multi_string(
  "run", [], "NAME=DIR: an experiments.evaluate --out folder (items.jsonl, predictions/)"
)
CASES = flags.DEFINE_list("cases", ["nvs", "object", "joint"], "cases with known motion")
OUT = flags.DEFINE_string("out", "", 'a folder for bands.md (the table) and bands.json ("" = print only)')


def _runs() -> dict[str, dict[str, str]]:
  """{run name: {item name: predicted image path}} of the --run folders."""
  from p3sim_jax.eval.runner import saved_predictions

  runs = {}
  for spec in RUNS.value:
    name, sep, folder = spec.partition("=")
    if not sep or not name or not folder:
      raise SystemExit(f"--run must be NAME=DIR, got {spec!r}")
    try:
      runs[name] = saved_predictions(folder)
    except FileNotFoundError as e:
      raise SystemExit(f"--run {name}: {e}") from e
  if not runs:
    raise SystemExit("give at least one --run NAME=DIR")
  return runs


def main(argv):
  del argv
  import numpy as np

  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.covisible_gap import pooled_psnr
  from p3sim_jax.eval.disoccluded_bands import BAND_EDGES, band_errors, band_index
  from p3sim_jax.eval.image_io import read_rgb
  from p3sim_jax.eval.synthetic import SyntheticBenchmark

  runs = _runs()
  n = len(BAND_EDGES) - 1
  bench = SyntheticBenchmark(DATA.value, load_clip, target_frames=(3, -1))
  sums: dict = {}
  for item_name in bench.item_names():
    case = item_name.split("/")[0]
    if case not in CASES.value:
      continue
    item = bench.load(item_name)
    band = band_index(item.regions["covisible"], item.regions["disoccluded"])
    for name, saved in runs.items():
      if item_name not in saved:
        raise SystemExit(f"run {name}: no prediction for {item_name}")
      e = band_errors(read_rgb(saved[item_name]), item.target_rgb, band, n)
      sums[(case, name)] = sums.get((case, name), 0) + e
  labels = [
    f"{lo:g}-{hi:g} px" if np.isfinite(hi) else f"> {lo:g} px" for lo, hi in zip(BAND_EDGES[:-1], BAND_EDGES[1:])
  ]
  lines = ["| case | run | " + " | ".join(labels) + " |", "|---|---|" + "---|" * n]
  summary: dict = {}
  for (case, name), e in sums.items():
    psnr = [pooled_psnr(s, int(c)) for s, c in e]
    summary.setdefault(case, {})[name] = {"psnr": psnr, "pixels": [int(c) // 3 for _, c in e]}
    lines.append(f"| {case} | {name} | " + " | ".join("-" if np.isnan(p) else f"{p:.2f}" for p in psnr) + " |")
  lines += [""] + [f"{case} pixels per band: {next(iter(rows.values()))['pixels']}" for case, rows in summary.items()]
  record = {"bands": labels, "cases": summary}
  print("\n".join(lines))
  print(json.dumps(record))
  if OUT.value:
    os.makedirs(OUT.value, exist_ok=True)
    for file, text in (("bands.md", "\n".join(lines) + "\n"), ("bands.json", json.dumps(record, indent=1) + "\n")):
      path = os.path.join(OUT.value, file)
      with open(path + ".tmp", "w") as f:  # each file whole or not at all
        f.write(text)
      os.replace(path + ".tmp", path)


if __name__ == "__main__":
  app.run(main)
