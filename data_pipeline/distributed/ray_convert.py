"""Dataset conversion (decode, estimate, write clips) on Ray Data: one sequence per task.

    summary = convert_ray("co3d", SRC, OUT, ConvertConfig(...), estimator_specs, workers=N)

The driver lists the sequences (a converter's cheap part: its annotation files); each Ray
actor builds the estimators once (a Depth Anything model, DIS) and runs the same
`ClipWriter.write_sequence` as `experiments.convert` on the sequences it is given, so the
clips are identical. Idempotent and resumable by the writer's per-sequence markers (a
re-executed bundle finds its sequences done and writes nothing); a sequence is all or
nothing; bad sequences are named in the summary (`OUT/convert_summary.json`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from data_pipeline.convert import FORMATS, ConvertError
from data_pipeline.convert.writer import SUMMARY, ClipWriter, ConvertConfig, ConvertSummary, ShortSequence, _write_json
from data_pipeline.estimators import ClipEstimators

log = logging.getLogger(__name__)


class ConvertSequences:
  """Ray Data UDF (one actor per worker): rows {sequence} -> {name, status (converted, skipped, short, bad), clips, frames, reason}."""

  def __init__(self, fmt: str, out: str, cfg: ConvertConfig, estimator_specs: dict):
    self.writer = ClipWriter(out, cfg, ClipEstimators.from_specs(**estimator_specs), fmt)

  def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {k: [] for k in ("name", "status", "clips", "frames", "reason")}
    for seq in batch["sequence"]:
      status, clips, reason = "converted", {}, ""
      if self.writer.is_done(seq.name):
        status = "skipped"
      else:
        try:
          clips = self.writer.write_sequence(seq)
        except ShortSequence as e:  # nothing written, not marked done
          status, reason = "short", str(e)
        except ValueError as e:  # ConvertError, ClipFormatError, EstimationError: named, rolled back
          status, reason = "bad", f"{type(e).__name__}: {e}"
      for k, v in zip(out, (seq.name, status, len(clips), sum(clips.values()), reason)):
        out[k].append(v)
    return {k: np.asarray(v) for k, v in out.items()}


def convert_ray(
  fmt: str,
  src: str,
  out: str,
  cfg: ConvertConfig,
  estimator_specs: dict | None = None,
  *,
  workers: int = 2,
  address: str | None = None,
  progress: Callable | None = None,
  **source_kw,
) -> ConvertSummary:
  """estimator_specs: keyword arguments of ClipEstimators.from_specs (depth, flow, poses, ...)."""
  import ray

  if fmt not in FORMATS:
    raise ValueError(f"unknown format {fmt!r} (known: {sorted(FORMATS)})")
  specs = dict(estimator_specs or {})
  ClipEstimators.from_specs(**specs)  # a bad spec fails here, not in every worker
  sequences = list(FORMATS[fmt](src, **source_kw))
  if cfg.max_sequences:
    sequences = sequences[: cfg.max_sequences]
  writer = ClipWriter(out, cfg, ClipEstimators(), fmt)
  todo = [s for s in sequences if not writer.is_done(s.name)]
  summary = ConvertSummary(format=fmt, sequences=len(sequences), skipped_done=len(sequences) - len(todo))
  t0 = time.perf_counter()
  if todo:
    if not ray.is_initialized():
      kw = {} if address else {"num_cpus": workers, "object_store_memory": 256 << 20}
      ray.init(address=address, include_dashboard=False, log_to_driver=False, **kw)
    ray.data.DataContext.get_current().enable_progress_bars = False
    ds = ray.data.from_items([{"sequence": s} for s in todo], override_num_blocks=len(todo))
    ds = ds.map_batches(
      ConvertSequences,
      fn_constructor_args=(fmt, out, cfg, specs),
      batch_size=1,
      batch_format="numpy",
      concurrency=workers,
      num_cpus=1,
    )
    bar = progress(total=len(todo), desc=f"convert {fmt} (ray, {workers} workers)", unit="seq") if progress else None
    for rec in ds.iter_rows():
      name, status = str(rec["name"]), str(rec["status"])
      if status == "converted":
        summary.converted += 1
        summary.clips += int(rec["clips"])
        summary.frames += int(rec["frames"])
      elif status == "skipped":
        summary.skipped_done += 1
      elif status == "short":
        log.warning("sequence %s gives no clip: %s", name, rec["reason"])
        summary.short[name] = str(rec["reason"])
      else:
        summary.bad[name] = str(rec["reason"])
      if bar is not None:
        bar.update(1)
        bar.set_postfix(clips=summary.clips, bad=len(summary.bad))
    if bar is not None:
      bar.close()
  summary.seconds = time.perf_counter() - t0
  _write_json(f"{writer.out}/{SUMMARY}", summary.as_dict())
  if summary.bad and not cfg.skip_bad:
    name = sorted(summary.bad)[0]
    raise ConvertError(f"{len(summary.bad)} bad sequences, e.g. {name!r}: {summary.bad[name]}")
  return summary
