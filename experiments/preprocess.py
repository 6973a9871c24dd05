"""Clips -> HLQ codes -> token store (resumable; split across processes).

    python -m experiments.preprocess --clips runs/quickstart/clips --out runs/quickstart/store \
        [--config experiments/configs/data_cpu.py] [--codec rgb=DIR --codec depth=DIR --codec flow=DIR] \
        [--shard i/n | --jax-distributed] [--skip-bad] [--verify] [--max-frames T] [--sequence-figure PNG]

--codec MODALITY=DIR loads a trained codec (p3sim_jax.tokenizer.load_codec); MODALITY=reference
uses the training-free reference codec (the default for every modality not given);
MODALITY=none leaves the modality out. --verify re-reads every complete clip (per-chunk
checksums, per-clip digests) and rewrites the damaged ones; without it, a run still redoes
complete clips whose shard files are gone. --out may be a local path or a kvstore URL (gs://...).
Prints a summary JSON as the last line.
"""

from __future__ import annotations

import json
import logging

from tqdm import tqdm

from data_pipeline.config_sections import rgb_render_rule
from experiments import cli
from experiments.preprocess_flags import (
  BATCH,
  CLIPS,
  CODEC,
  CONFIG,
  FIGURE,
  JAX_DISTRIBUTED,
  MAX_FRAMES,
  OUT,
  SHARD,
  SKIP_BAD,
  VERIFY,
)


def main(argv):
  del argv
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
  from data_pipeline.preprocess import build_codecs, preprocess

  config = CONFIG.value
  if SHARD.value:
    try:
      i, n = (int(x) for x in SHARD.value.split("/"))
    except ValueError:
      raise ValueError(f"--shard {SHARD.value!r}: expected i/n, e.g. 0/4") from None
  elif JAX_DISTRIBUTED.value:
    import jax

    jax.distributed.initialize()
    i, n = jax.process_index(), jax.process_count()
  else:
    i, n = 0, 1
  codecs = build_codecs(config.sequence, CODEC.value)
  logging.info("codecs: %s", {m: c.identity for m, c in codecs.items()})
  summary = preprocess(
    CLIPS.value,
    OUT.value or config.data.store,
    codecs,
    config.sequence,
    shard=(i, n),
    skip_bad=SKIP_BAD.value,
    verify=VERIFY.value,
    max_frames=MAX_FRAMES.value,
    batch=BATCH.value,
    progress=tqdm,
    flow_gaps=int(config.data.get("flow_gaps", 1)),
    rgb_render=rgb_render_rule(config.data),
    flow_reference=str(config.data.get("flow_reference", "image")),
  )
  d = summary.as_dict()
  verified = f" ({d['verified']} verified)" if VERIFY.value else ""
  print(
    f"preprocess shard {i}/{n}: wrote {d['written']} clips ({d['frames']} frames, "
    f"{d['frames_per_s']:.1f} frames/s), skipped {d['skipped_complete']} complete, {d['bad_count']} bad, "
    f"{len(d['repaired'])} damaged and rewritten{verified}; "
    f"index {'written' if d['index_written'] else 'pending other shards'}"
  )
  if d["render_pairs"]:
    print(
      f"rgb_render: {d['render_pairs']} pairs rendered by Gamma in {d['render_s']:.1f} s "
      f"({1e3 * d['render_s'] / d['render_pairs']:.1f} ms per pair), encoded in {d['render_encode_s']:.1f} s "
      f"({1e3 * d['render_encode_s'] / d['render_pairs']:.1f} ms per pair); the whole run {d['seconds']:.1f} s"
    )
  if FIGURE.value and summary.index_written:
    from data_pipeline.sequence_figure import write_sequence_figure
    from data_pipeline.sequence_recipe import SequenceRecipe
    from data_pipeline.token_store import TokenStore
    from data_pipeline.training_sequences import SequenceBuilder

    builder = SequenceBuilder(
      TokenStore(OUT.value or config.data.store), SequenceRecipe.from_config(config), config.data.seed
    )
    d["sequence_figure"] = write_sequence_figure(FIGURE.value, builder)
    print(f"wrote {FIGURE.value}")
  print(json.dumps(d))


if __name__ == "__main__":
  cli.run(main)
