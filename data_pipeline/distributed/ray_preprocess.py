"""Clips -> token store on Ray Data: the same per-clip work and the same store, at dataset scale.

    summary = preprocess_ray(clips_dir, store, codec_factory, seq_cfg, workers=N)

Why Ray Data (not Apache Beam): it installs beside this project's stack without moving a
pinned package (Beam's SDK pins protobuf < 7 and python-dateutil < 3, below what jax /
orbax / tensorboardX run with here), runs Python UDFs that hold JAX codecs in long-lived
actors (a codec is built and compiled once per worker, not per bundle), streams with
backpressure (decode, encode and write overlap; nothing is materialised), and runs the same
program on a laptop (`ray.init()` starts a local cluster) and on a cluster (`ray.init(
address="auto")` on a KubeRay / `ray up` / TPU-VM cluster). levanter builds its token
caches the same way.

The work:
- the driver lists the clips, writes or checks the store's plan (`preprocess.store_plan`,
  the same as `experiments.preprocess`), and sends the rows not yet complete;
- each worker (`EncodeClips`, one Ray actor) loads a clip, runs `preprocess.encode_clip`
  (the single per-clip code path) and `StoreWriter.write_clip` (arrays, then the completion
  marker);
- idempotent: a worker skips a row whose completion marker exists, so a bundle that Ray
  re-executes after a lost worker or a preemption writes nothing twice; a row written but
  not marked is simply rewritten with the same bytes;
- resumable: a rerun sends only rows without markers;
- bad clips are counted and named (`summary.bad`, reasons in `bad_reasons`); with skip_bad
  they are marked bad in the store and the index leaves them out, else the run stops
  naming them (the clips already written stay complete);
- progress: a tqdm bar with clips/s on the driver; the summary goes to the store as
  `preprocess_summary.json` and is returned.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Mapping

import numpy as np

from data_pipeline import clip_format
from data_pipeline.preprocess import BadClipError, Codec, Summary, check_codecs, encode_clip, scan_clips, store_plan
from data_pipeline.token_store import StoreWriter

log = logging.getLogger(__name__)
SUMMARY_KEY = "preprocess_summary.json"


@dataclasses.dataclass
class RaySummary(Summary):
  engine: str = "ray"
  workers: int = 0
  bad_reasons: dict[str, str] = dataclasses.field(default_factory=dict)
  skipped_by_worker: int = 0  # rows found complete by a worker (re-executed bundles)

  def as_dict(self):
    d = super().as_dict()
    d["clips_per_s"] = self.written / self.seconds if self.seconds else 0.0
    d["clips_per_s_per_worker"] = d["clips_per_s"] / self.workers if self.workers else 0.0
    return d


class EncodeClips:
  """Ray Data UDF (one actor per worker): rows {row, path, name} -> {row, name, status, frames, ...}."""

  def __init__(self, codec_factory: Callable[[], Mapping[str, Codec]], out: str, plan: dict, opts: dict):
    self.codecs = codec_factory()
    self.writer = StoreWriter(out, plan)  # reopens the store; refuses a different plan
    self.opts = opts

  def is_complete(self, row: int) -> bool:
    return self.writer.kv.read_json(f"complete/{row:09d}.json") is not None

  def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {k: [] for k in ("row", "name", "status", "frames", "truncated", "reason")}
    for row, path, name in zip(batch["row"], batch["path"], batch["name"]):
      row, path, name = int(row), str(path), str(name)
      status, frames, truncated, reason = "written", 0, False, ""
      if self.is_complete(row):
        status = "skipped"
      else:
        try:
          clip = clip_format.load_clip(path)
        except Exception as e:  # a corrupt or vanished clip: named, never half-written
          status, reason = "bad", f"{type(e).__name__}: {e}"
        else:
          o = self.opts
          codes, frames, truncated = encode_clip(
            clip,
            self.codecs,
            o["image_size"],
            o["max_frames"],
            o["batch"],
            o["flow_gaps"],
            o["rgb_render"],
            flow_reference=o.get("flow_reference", "image"),
          )
          self.writer.write_clip(name, codes)
      for k, v in zip(out, (row, name, status, frames, truncated, reason)):
        out[k].append(v)
    return {k: np.asarray(v) for k, v in out.items()}


def preprocess_ray(
  clips_dir: str,
  out: str,
  codec_factory: Callable[[], Mapping[str, Codec]],
  seq_cfg,
  *,
  workers: int = 2,
  clips_per_batch: int = 4,
  skip_bad: bool = False,
  max_frames: int | None = None,
  batch: int = 16,
  flow_gaps: int = 1,
  rgb_render: bool = False,
  flow_reference: str = "image",
  address: str | None = None,
  progress: Callable | None = None,
) -> RaySummary:
  """Encode every clip under clips_dir into the store `out` with `workers` Ray actors.

  codec_factory: a picklable callable building {modality: codec}, run once in each worker.
  address: None starts (or joins) a local Ray; "auto" or "ray://host:port" joins a cluster.
  """
  import ray

  codecs = codec_factory()
  check_codecs(codecs, seq_cfg)
  paths = clip_format.list_clips(clips_dir)
  if not paths:
    raise BadClipError(f"no clips under {clips_dir}")
  names = [os.path.basename(p) for p in paths]
  if max_frames is None:
    # As the loop does: with skip_bad an unreadable clip does not stop the plan (its worker
    # then names it bad); without it, the first bad clip is a BadClipError here.
    readable, _ = scan_clips(paths, skip_bad)
    if not readable:
      raise BadClipError(f"no readable clips under {clips_dir}")
    max_frames = max(readable.values())
  plan = store_plan(names, codecs, seq_cfg, max_frames, flow_gaps, rgb_render, flow_reference)
  writer = StoreWriter(out, plan)
  done = writer.completed_rows()
  todo = [r for r in range(len(paths)) if r not in done]
  summary = RaySummary(planned=len(paths), assigned=len(paths), skipped_complete=len(done), workers=workers)
  t0 = time.perf_counter()
  if todo:
    if not ray.is_initialized():
      kw = {} if address else {"num_cpus": workers, "object_store_memory": 256 << 20}
      ray.init(address=address, include_dashboard=False, log_to_driver=False, **kw)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False  # ours below counts clips, not blocks
    opts = {
      "image_size": seq_cfg.image_size,
      "max_frames": max_frames,
      "batch": batch,
      "flow_gaps": flow_gaps,
      "rgb_render": rgb_render,
      "flow_reference": flow_reference,
    }
    items = [{"row": r, "path": os.path.abspath(paths[r]), "name": names[r]} for r in todo]
    ds = ray.data.from_items(items, override_num_blocks=max(1, -(-len(items) // clips_per_batch)))
    ds = ds.map_batches(
      EncodeClips,
      fn_constructor_args=(codec_factory, out, plan, opts),
      batch_size=clips_per_batch,
      batch_format="numpy",
      concurrency=workers,
      num_cpus=1,
    )  # Ray Data restarts a lost actor and re-runs its bundles; the completion markers make that a no-op
    bar = progress(total=len(todo), desc=f"preprocess (ray, {workers} workers)", unit="clip") if progress else None
    for rec in ds.iter_rows():
      status = str(rec["status"])
      if status == "written":
        summary.written += 1
        summary.frames += int(rec["frames"])
        summary.truncated += int(bool(rec["truncated"]))
      elif status == "skipped":
        summary.skipped_by_worker += 1
      else:
        summary.bad.append(str(rec["name"]))
        summary.bad_reasons[str(rec["name"])] = str(rec["reason"])
      if bar is not None:
        bar.update(1)
        bar.set_postfix(clips_per_s=f"{summary.written / (time.perf_counter() - t0):.2f}", bad=len(summary.bad))
    if bar is not None:
      bar.close()
  summary.seconds = time.perf_counter() - t0
  summary.bad.sort()
  if summary.bad and not skip_bad:
    first = summary.bad[0]
    raise BadClipError(
      f"{len(summary.bad)} bad clips, e.g. {first!r}: {summary.bad_reasons[first]} "
      f"(rerun with skip_bad to leave them out; written clips are kept)"
    )
  for name in summary.bad:
    writer.mark_bad(name, summary.bad_reasons[name])
  summary.index_written = writer.finalize()
  writer.kv.write_json(SUMMARY_KEY, summary.as_dict())
  log.info("preprocess (ray): %s", summary.as_dict())
  return summary
