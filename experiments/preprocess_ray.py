"""Clips -> token store on Ray Data (data_pipeline.distributed): the same store as experiments.preprocess.

    python -m experiments.preprocess_ray --clips CLIPS --out STORE [--workers 8] \
        [--config experiments/configs/data_cpu.py] [--codec rgb=DIR ...] [--skip-bad] [--max-frames T]
    # on a cluster (head node, or any node with RAY_ADDRESS set): --address auto

Same flags as experiments.preprocess (minus --shard / --jax-distributed: Ray splits the
work); every worker builds the codecs once from the same --codec specs. Resumable (a rerun
writes only clips without a completion marker). Prints a summary JSON as the last line; the
store also keeps it as preprocess_summary.json.
"""

from __future__ import annotations

import functools
import json
import logging

from absl import flags
from tqdm import tqdm

from data_pipeline.config_sections import rgb_render_rule
from experiments import cli
from experiments import preprocess_flags as shared  # the flags of experiments.preprocess (--clips, --out, --codec, ...)

WORKERS = flags.DEFINE_integer("workers", 2, "Ray actors encoding clips (one CPU each)")
ADDRESS = flags.DEFINE_string("address", None, "Ray cluster to join ('auto', 'ray://host:10001'); default: local")
CLIPS_PER_BATCH = flags.DEFINE_integer("clips-per-batch", 4, "clips per Ray bundle (the unit a retry re-runs)")


def main(argv):
  del argv
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  from data_pipeline.distributed.ray_preprocess import preprocess_ray
  from data_pipeline.preprocess import build_codecs

  config = shared.CONFIG.value
  if shared.SHARD.value or shared.JAX_DISTRIBUTED.value:
    raise SystemExit("--shard / --jax-distributed do not apply: Ray splits the clips across its workers")
  factory = functools.partial(build_codecs, config.sequence, list(shared.CODEC.value))
  summary = preprocess_ray(
    shared.CLIPS.value,
    shared.OUT.value or config.data.store,
    factory,
    config.sequence,
    workers=WORKERS.value,
    clips_per_batch=CLIPS_PER_BATCH.value,
    skip_bad=shared.SKIP_BAD.value,
    max_frames=shared.MAX_FRAMES.value,
    batch=shared.BATCH.value,
    flow_gaps=int(config.data.get("flow_gaps", 1)),
    rgb_render=rgb_render_rule(config.data),
    flow_reference=str(config.data.get("flow_reference", "image")),
    address=ADDRESS.value,
    progress=tqdm,
  )
  d = summary.as_dict()
  print(
    f"preprocess (ray, {d['workers']} workers): wrote {d['written']} clips ({d['clips_per_s']:.2f} clips/s, "
    f"{d['clips_per_s_per_worker']:.2f} per worker), skipped {d['skipped_complete']} complete, {d['bad_count']} bad"
  )
  print(json.dumps(d))


if __name__ == "__main__":
  cli.run(main)
