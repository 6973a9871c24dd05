"""The evaluation loop: score a predictor (or a folder of predicted images) on a benchmark.

Writes into `out_dir`:
  run.json         what was evaluated (a resumed run must match it)
  items.jsonl      one JSON object per scored item (appended as each batch of `batch_items` is
                   done: resumable); with a predictor that has a `diagnostics(item)` hook (p3sim:
                   teacher-forced NLL of the truth, p3sim_jax/eval/diagnostics.py; one call per
                   batch through `diagnostics_many(items)` where it has that), its metrics and a
                   "diagnostics" field
  failures.jsonl   items that were missing or corrupt, by name, with the error
  aggregate.json   means over scored items of the per-item values (PSNR too, as the public
                   benchmarks average it); undefined values (NaN) are skipped and the number
                   of items that had one is given as `<metric>_items`; `by_group` splits
                   by synthetic case or SEVA dataset folder; `median` holds per-item medians
  grid.png         source | prediction | target for the first few items
  predictions/     the predictor's images in the benchmark's predictions layout
"""

from __future__ import annotations

import functools
import json
import logging
import math
import os
import sys
from collections import defaultdict

import numpy as np
from tqdm import tqdm

from p3sim_jax.eval.benchmark import Benchmark
from p3sim_jax.eval.image_io import ImageFileError, quantize, read_rgb, write_rgb
from p3sim_jax.eval.items import ItemError, Prediction, validate_prediction
from p3sim_jax.eval.scoring import Scorer

log = logging.getLogger(__name__)

ITEMS, FAILURES, AGGREGATE, RUN, GRID, PREDICTIONS = (
  "items.jsonl",
  "failures.jsonl",
  "aggregate.json",
  "run.json",
  "grid.png",
  "predictions",
)


def _clean(x):
  """JSON-safe: NaN / inf -> None, numpy scalars -> Python."""
  if isinstance(x, dict):
    return {k: _clean(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_clean(v) for v in x]
  if isinstance(x, (np.floating, float)):
    return None if not math.isfinite(float(x)) else float(x)
  if isinstance(x, np.integer):
    return int(x)
  return x


def _read_jsonl(path: str) -> list[dict]:
  if not os.path.exists(path):
    return []
  out = []
  with open(path) as f:
    for line in f:
      line = line.strip()
      if line:
        try:
          out.append(json.loads(line))
        except json.JSONDecodeError:  # a line cut by a crash: that item is redone
          log.warning("ignoring a truncated line in %s", path)
  return out


def _mean_metrics(records: list[dict]) -> dict:
  vals = defaultdict(list)
  for r in records:
    for k, v in r["metrics"].items():
      if v is not None and math.isfinite(v):
        vals[k].append(v)
  out = {k: float(np.mean(v)) for k, v in sorted(vals.items())}
  out.update({f"{k}_items": len(v) for k, v in sorted(vals.items()) if len(v) != len(records)})
  if vals:
    out["median"] = {k: float(np.median(v)) for k, v in sorted(vals.items())}
  return out


def aggregate(records: list[dict], failures: dict[str, str], run: dict) -> dict:
  agg = dict(run)
  agg.update({"psnr": None, "ssim": None, "lpips": None})
  if run.get("benchmark") in ("3deditbench", "synthetic"):
    agg["edit_adherence"] = None
  agg.update(_mean_metrics(records))
  groups = defaultdict(list)
  for r in records:
    if r.get("group"):
      groups[r["group"]].append(r)
  if groups:
    agg["by_group"] = {g: dict(items=len(rs), **_mean_metrics(rs)) for g, rs in sorted(groups.items())}
  if "edit_adherence" in agg and agg["edit_adherence"] is None and records:
    agg["edit_adherence_note"] = (
      "no item had both masks: the 'gt' mask source needs exact target labels (synthetic) and "
      "predicted labels (Prediction.seg); for 3DEditBench use --config.mask_source=sam:/path/to/sam.pth"
    )
  agg["items"] = len(records)
  agg["failed"] = len(failures)
  agg["failed_items"] = sorted(failures)
  return _clean(agg)


def _add_diagnostics(scored: list, predictor) -> None:
  """A predictor's optional diagnostics, called after the batch's predictions with the whole
  items (ground truth included); scored: [(record, item)]. `diagnostics_many(items)` (one
  teacher-forced call for the batch) where the predictor has it and the batch has several
  items, else `diagnostics(item)` per item: {"metrics": {name: float}, "detail": JSON} joins
  the record (metrics averaged in the aggregate like the others). A failing hook never costs
  the item."""
  items = [item for _, item in scored]
  many = getattr(predictor, "diagnostics_many", None)
  many = many if callable(many) and len(items) > 1 else None
  extras = _batched_or_each(many, predictor.diagnostics, items, f"{predictor.name}.diagnostics_many")
  for (rec, item), extra in zip(scored, extras):
    if isinstance(extra, Exception):
      rec["diagnostics_error"] = f"{type(extra).__name__}: {extra}"
      log.warning("item %s: diagnostics failed: %s", item.name, rec["diagnostics_error"])
      continue
    extra = extra or {}
    rec["metrics"].update(extra.get("metrics", {}))
    if "detail" in extra:
      rec["diagnostics"] = extra["detail"]


def _predict(predictor, items: list, batch: int) -> list:
  """Each item's Prediction, or the Exception it raised. A predictor with
  `predict_many(requests, pad_to=batch)` gets the whole batch in one call (p3sim: one batched
  simulator step); otherwise `predict` runs per item."""
  requests = [item.request() for item in items]
  many = getattr(predictor, "predict_many", None)
  many = functools.partial(many, pad_to=batch) if batch > 1 and callable(many) else None
  return _batched_or_each(many, predictor.predict, requests, f"{predictor.name}.predict_many")


def _batched_or_each(many, one, args: list, what: str) -> list:
  """`many(args)` in one call when given, else `one(arg)` per argument: each result, or the
  Exception it raised. A failing batched call (or one returning the wrong number of
  results) fails every item of it, each reported by name; a failing single call only its own."""
  if many is not None:
    try:
      out = list(many(args))
      if len(out) != len(args):
        raise RuntimeError(f"{what} returned {len(out)} results for {len(args)} items")
    except Exception as e:
      return [e] * len(args)
    return out
  out = []
  for a in args:
    try:
      out.append(one(a))
    except Exception as e:
      out.append(e)
  return out


def prediction_folder(out_dir: str) -> str:
  """Where an `evaluate` out_dir's predicted images are: its predictions/ folder, or for a run that
  scored a folder of predictions (run.json source "predictions:DIR") that folder."""
  path = os.path.join(out_dir, RUN)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{out_dir}: no {RUN} (not an evaluation's out folder)")
  with open(path) as f:
    source = json.load(f).get("source", "")
  return source.split(":", 1)[1] if source.startswith("predictions:") else os.path.join(out_dir, PREDICTIONS)


def saved_predictions(out_dir: str) -> dict[str, str]:
  """{item name: path of its predicted image} of every item an `evaluate` out_dir scored."""
  path = os.path.join(out_dir, ITEMS)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{out_dir}: no {ITEMS} (not an evaluation's out folder)")
  root = prediction_folder(out_dir)
  return {r["name"]: os.path.join(root, r["prediction"]) for r in _read_jsonl(path)}


def load_prediction_file(predictions_dir: str, rel: str, item) -> Prediction:
  path = os.path.join(predictions_dir, rel)
  if not os.path.exists(path):
    raise ImageFileError(f"item {item.name!r}: prediction {path} is missing")
  pred = Prediction(rgb=read_rgb(path))
  if pred.rgb.shape[:2] != item.target_rgb.shape[:2]:
    raise ItemError(
      f"item {item.name!r}: prediction {path} is {pred.rgb.shape[1]}x{pred.rgb.shape[0]} "
      f"but the processed ground truth is {item.target_rgb.shape[1]}x{item.target_rgb.shape[0]} "
      "(predictions are never resized: write them at the benchmark's resolution)"
    )
  return pred


def evaluate(
  benchmark: Benchmark,
  out_dir: str,
  scorer: Scorer,
  predictor=None,
  predictions_dir: str | None = None,
  run_info: dict | None = None,
  limit: int | None = None,
  grid_items: int = 4,
  batch_items: int = 1,
) -> dict:
  """Score every item (skipping those already in out_dir/items.jsonl); return the aggregate.

  batch_items: items predicted per call of a predictor that has `predict_many` (p3sim: one
  batched simulator step); each item is written to items.jsonl when its batch is done, so an
  interrupted run resumes after the last finished batch."""
  if (predictor is None) == (predictions_dir is None):
    raise ValueError("evaluate: pass exactly one of predictor= and predictions_dir=")
  os.makedirs(out_dir, exist_ok=True)
  run = dict(
    run_info or {},
    benchmark=benchmark.name,
    source=(
      f"predictor:{predictor.name}" if predictor is not None else f"predictions:{os.path.abspath(predictions_dir)}"
    ),
  )
  run_path = os.path.join(out_dir, RUN)
  if os.path.exists(run_path):
    with open(run_path) as f:
      prev = json.load(f)
    if prev != _clean(run):
      raise ValueError(f"{out_dir} holds a different run ({prev}); resume only the same run, or use a new --out")
  with open(run_path, "w") as f:
    json.dump(_clean(run), f, indent=1, sort_keys=True)

  names = benchmark.item_names()
  if limit:
    names = names[:limit]
  done = {r["name"]: r for r in _read_jsonl(os.path.join(out_dir, ITEMS)) if r.get("name") in set(names)}
  failures: dict[str, str] = dict(getattr(benchmark, "listing_errors", {}))
  todo = [n for n in names if n not in done]
  if done:
    log.info("resuming: %d of %d items already scored", len(done), len(names))
  pred_out = os.path.join(out_dir, PREDICTIONS)
  batch = max(int(batch_items), 1) if predictor is not None else 1
  with open(os.path.join(out_dir, ITEMS), "a") as items_f:
    progress = tqdm(
      total=len(todo),
      desc=f"{benchmark.name}:{run['source'].split(':')[0]}",
      file=sys.stderr,
      unit="item",
      dynamic_ncols=True,
    )
    for start in range(0, len(todo), batch):
      chunk = todo[start : start + batch]
      loaded = []  # (name, item, prediction file)
      for name in chunk:
        try:
          loaded.append((name, benchmark.load(name), benchmark.prediction_file(name)))
        except Exception as e:  # reported by name and counted, never dropped silently
          failures[name] = f"{type(e).__name__}: {e}"
          log.warning("item %s failed: %s", name, failures[name])
      if predictor is not None and loaded:
        preds = _predict(predictor, [item for _, item, _ in loaded], batch)
      scored = []  # (record, item), written once the batch's diagnostics are in
      for k, (name, item, rel) in enumerate(loaded):
        try:
          if predictor is not None:
            if isinstance(preds[k], Exception):
              raise preds[k]
            pred = validate_prediction(preds[k], item)
            pred.rgb = quantize(pred.rgb)  # score exactly what the PNG below holds
            os.makedirs(os.path.dirname(os.path.join(pred_out, rel)), exist_ok=True)
            write_rgb(os.path.join(pred_out, rel), pred.rgb)
          else:
            pred = load_prediction_file(predictions_dir, rel, item)
          metrics = scorer(item, pred)
        except Exception as e:  # reported by name and counted, never dropped silently
          failures[name] = f"{type(e).__name__}: {e}"
          log.warning("item %s failed: %s", name, failures[name])
          continue
        scored.append(({"name": name, "group": item.meta.get("group"), "prediction": rel, "metrics": metrics}, item))
      if predictor is not None and callable(getattr(predictor, "diagnostics", None)) and scored:
        _add_diagnostics(scored, predictor)
      for rec, _ in scored:
        rec = _clean(rec)
        items_f.write(json.dumps(rec) + "\n")
        done[rec["name"]] = rec
      items_f.flush()
      progress.update(len(chunk))
    progress.close()

  with open(os.path.join(out_dir, FAILURES), "w") as f:
    for name, err in sorted(failures.items()):
      f.write(json.dumps({"name": name, "error": err}) + "\n")
  records = [done[n] for n in names if n in done]
  agg = aggregate(records, failures, run)
  with open(os.path.join(out_dir, AGGREGATE), "w") as f:
    json.dump(agg, f, indent=1, sort_keys=True)
  if records and grid_items > 0:
    try:
      from p3sim_jax.eval.grid import write_grid

      write_grid(
        os.path.join(out_dir, GRID), benchmark, records[:grid_items], predictions_dir if predictor is None else pred_out
      )
    except Exception as e:  # a picture must never cost the numbers
      log.warning("could not write %s: %s", GRID, e)
  return agg
