"""Sequence-construction speed from a local token store, per core.

    python -m experiments.bench.pipeline [--clips 64 --frames 8 --examples 400 --repeats 3]

Builds a store of random codes at 256 px (16x16 patches, rgb 4 / depth 2 / flow 2 codes,
codebook 64000), then times SequenceBuilder (plan + tensorstore read + serialise) in this
one process for 4096 and 8192 tokens, then the whole grain loader with worker processes
(wall clock, bounded by the cores this machine has free). "Per core" = sequences per CPU-second of this
process (all its threads, tensorstore's I/O threads included), which other processes on
shared cores do not distort; wall-clock rates are printed beside it. Goal: >= 500
sequences/s per core at 4096. Last
line: one JSON object (medians over repeats; the machine's load average beside them,
since other processes share the cores).
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time

import numpy as np
from absl import flags
from tqdm import tqdm

from experiments import cli

flags.DEFINE_integer("clips", 64, "clips in the store")
flags.DEFINE_integer("frames", 8, "frames per clip")
flags.DEFINE_integer("examples", 400, "sequences per timing run")
flags.DEFINE_integer("repeats", 3, "timing runs per length (median reported)")
flags.DEFINE_string("workdir", None, "where to build the store (default: a temporary directory)")
flags.DEFINE_integer("loader_workers", 2, "grain workers for the end-to-end loader figure (-1: skip it)")
flags.DEFINE_integer("loader_batches", 20, "global batches timed for the loader figure")
FLAGS = flags.FLAGS


def build_random_store(path: str, seq_cfg, clips: int, frames: int, seed: int = 0) -> None:
  from data_pipeline.token_store import StoreWriter, make_plan

  rng = np.random.default_rng(seed)
  g = seq_cfg.image_size // seq_cfg.patch_size
  mods = {
    m: {"n_codes": s.n_codes, "codebook_size": s.codebook_size, "codec": "random"}
    for m, s in seq_cfg.modalities.items()
  }
  names = [f"clip_{i:05d}" for i in range(clips)]
  w = StoreWriter(
    path,
    make_plan(
      image_size=seq_cfg.image_size, patch_size=seq_cfg.patch_size, max_frames=frames, clip_names=names, modalities=mods
    ),
  )
  for name in tqdm(names, desc="building store", unit="clip"):
    codes = {
      m: rng.integers(0, s["codebook_size"], (frames - (m == "flow"), g, g, s["n_codes"])) for m, s in mods.items()
    }
    w.write_clip(name, codes)
  assert w.finalize()


def time_builder(config, store, length: int, examples: int, repeats: int) -> dict:
  from data_pipeline.sequence_recipe import SequenceRecipe
  from data_pipeline.training_sequences import SequenceBuilder

  builder = SequenceBuilder(store, SequenceRecipe.from_config(config, length=length), seed=0)
  n = len(builder.usable_clips)
  for i in range(20):  # warm caches (allocator tables, shard indexes)
    builder(i, i % n)
  rates, wall, plan_us = [], [], []
  index = 1000
  for _ in range(repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(examples):
      out = builder(index, (index * 7919) % n)
      index += 1
      assert out["tokens"].shape == (length,)
    rates.append(examples / (time.process_time() - c0))
    wall.append(examples / (time.perf_counter() - t0))
    t0 = time.perf_counter()
    for i in range(examples):
      builder.plan(5, i, i % n)
    plan_us.append((time.perf_counter() - t0) / examples * 1e6)
  return {
    "seq_per_s": statistics.median(rates),
    "all": [round(r, 1) for r in rates],
    "wall_seq_per_s": statistics.median(wall),
    "plan_us": statistics.median(plan_us),
  }


def time_loader(config, path: str, workers: int, batches: int) -> dict:
  """Whole loader (grain workers + global jax.Array assembly), wall clock, after start-up."""
  # Batches still in flight when the loader closes leave shared-memory segments that
  # multiprocessing's resource tracker unlinks at exit, with a warning printed after our
  # JSON line; the tracker process inherits this filter.
  os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
  import jax
  from jax.sharding import Mesh

  from data_pipeline.loader import make_train_loader

  c = config.copy_and_resolve_references()
  c.data.store, c.data.worker_count, c.data.global_batch = path, workers, 32
  mesh = Mesh(np.array(jax.devices()[:1]).reshape(1, 1, 1), ("data", "fsdp", "tensor"))
  loader = make_train_loader(c, mesh)
  try:
    t0 = time.perf_counter()
    next(loader)
    startup = time.perf_counter() - t0
    for _ in range(3):
      next(loader)
    t0 = time.perf_counter()
    for _ in range(batches):
      jax.block_until_ready(next(loader))
    rate = batches * 32 / (time.perf_counter() - t0)
  finally:
    loader.close()
  return {"loader_seq_per_s_4096": round(rate, 1), "loader_workers": workers, "loader_startup_s": round(startup, 1)}


def main(argv):
  del argv
  from data_pipeline.token_store import TokenStore
  from experiments.configs import common_sequence as cs

  config = cs.get_config()  # 256 px, the paper's codes and codebook
  tmp = None
  path = FLAGS.workdir
  if path is None:
    tmp = tempfile.TemporaryDirectory()
    path = os.path.join(tmp.name, "store")
  t0 = time.perf_counter()
  build_random_store(path, config.sequence, FLAGS.clips, FLAGS.frames)
  build_s = time.perf_counter() - t0
  store = TokenStore(path)
  result = {
    "store_clips": FLAGS.clips,
    "store_frames": FLAGS.frames,
    "store_build_s": round(build_s, 2),
    "image_size": config.sequence.image_size,
    "examples_per_run": FLAGS.examples,
    "repeats": FLAGS.repeats,
    "cpu": os.cpu_count(),
  }
  for length in (4096, 8192):
    r = time_builder(config, store, length, FLAGS.examples, FLAGS.repeats)
    print(
      f"{length} tokens: {r['seq_per_s']:.0f} sequences per CPU-second (runs {r['all']}), "
      f"{r['wall_seq_per_s']:.0f}/s wall; plan {r['plan_us']:.0f} us/sequence"
    )
    result[f"seq_per_s_per_core_{length}"] = round(r["seq_per_s"], 1)
    result[f"runs_{length}"] = r["all"]
    result[f"wall_seq_per_s_{length}"] = round(r["wall_seq_per_s"], 1)
    result[f"plan_us_{length}"] = round(r["plan_us"], 1)
    result[f"tokens_per_s_per_core_{length}"] = round(r["seq_per_s"] * length)
  # Without tensorstore's cache every read also fetches the clip's shard index: the case of
  # a store far larger than memory (millions of clips).
  r = time_builder(config, TokenStore(path, cache_bytes=0), 4096, FLAGS.examples, FLAGS.repeats)
  print(f"4096 tokens, no tensorstore cache: {r['seq_per_s']:.0f} sequences per CPU-second")
  result["seq_per_s_per_core_4096_no_cache"] = round(r["seq_per_s"], 1)
  if FLAGS.loader_workers >= 0:
    r = time_loader(config, path, FLAGS.loader_workers, FLAGS.loader_batches)
    print(
      f"loader, {r['loader_workers']} grain workers, global batch 32: {r['loader_seq_per_s_4096']:.0f} "
      f"sequences/s wall (start-up {r['loader_startup_s']} s)"
    )
    result.update(r)
  result["load_average_1min"] = round(os.getloadavg()[0], 2)
  result["goal_seq_per_s_per_core_4096"] = 500
  result["meets_goal"] = result["seq_per_s_per_core_4096"] >= 500
  if tmp is not None:
    tmp.cleanup()
  print(json.dumps(result))


if __name__ == "__main__":  # the guard matters: grain workers are spawned
  cli.run(main)
