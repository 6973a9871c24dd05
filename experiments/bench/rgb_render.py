"""What target-RGB evidence costs the data pipeline: rendering it once per pair into the store,
against reading it per training sequence.

    python -m experiments.bench.rgb_render --clips runs/quickstart/clips --store runs/quickstart/store \
        [--config experiments/configs/quickstart.py] [--render_clips 4] [--examples 200]

1. Store side (data_pipeline/rgb_render.py, as experiments.preprocess runs it): Gamma's
   render of frame t into t + g for every pair of --render_clips clips (g = 1..data.flow_gaps,
   each source frame's geometry built once), then the RGB codec's encode of those renders
   (--codec, default the reference codec): seconds per pair, wall and CPU.
2. Loader side: SequenceBuilder (plan + store read + serialise) on --store with
   data.rgb_evidence on and off, sequences per CPU-second of this process.
The render is paid once per pair at preprocessing; a loader rendering per sequence would pay
the store side's per-pair cost for every sequence, which the ratio below makes explicit.
3. What the evidence asks of Psi (data_pipeline.recipe_stats.evidence_queries, --examples
   sequences with data.rgb_evidence on): the target RGB queries next to a rendered patch
   (hole filling from rendered neighbours) against those deeper in a hole.
Last line: one JSON object (medians over --repeats).
"""

from __future__ import annotations

import json
import os
import statistics
import time

from absl import flags

from experiments import cli

flags.DEFINE_string("clips", "runs/quickstart/clips", "clip directory (renders are timed on its first clips)")
flags.DEFINE_string("store", "", "a token store built with data.rgb_evidence (loader timing; empty: skip it)")
flags.DEFINE_string("config", "experiments/configs/quickstart.py", "pretraining config (sequence, modes, flow_gaps)")
flags.DEFINE_string("codec", "reference", "RGB codec directory, or 'reference'")
flags.DEFINE_integer("render_clips", 4, "clips whose pairs are rendered")
flags.DEFINE_integer("examples", 200, "sequences per loader timing run")
flags.DEFINE_integer("repeats", 3, "loader timing runs per setting")
FLAGS = flags.FLAGS


def store_side(config, clips_dir: str, n: int, codec) -> dict:
  """The renders' cost as experiments.preprocess pays it (preprocess.encode_clip's timings)."""
  from data_pipeline import clip_format
  from data_pipeline.config_sections import rgb_render_rule
  from data_pipeline.preprocess import encode_clip

  with config.unlocked():
    config.data.rgb_evidence = True
  timings: dict = {}
  for p in clip_format.list_clip_dirs(clips_dir)[:n]:
    clip = clip_format.load_clip(p)
    encode_clip(
      clip,
      {"rgb": codec},
      config.sequence.image_size,
      clip.num_frames,
      16,
      int(config.data.flow_gaps),
      rgb_render_rule(config.data),
      timings,
    )
  pairs = max(int(timings.get("render_pairs", 0)), 1)
  return dict(
    render_pairs=int(timings.get("render_pairs", 0)),
    render_ms_per_pair=1e3 * timings.get("render_s", 0.0) / pairs,
    render_cpu_ms_per_pair=1e3 * timings.get("render_cpu_s", 0.0) / pairs,
    encode_ms_per_pair=1e3 * timings.get("render_encode_s", 0.0) / pairs,
  )


def loader_side(config, store_path: str, examples: int, repeats: int) -> dict:
  from data_pipeline.recipe_stats import evidence_queries
  from data_pipeline.sequence_recipe import SequenceRecipe
  from data_pipeline.token_store import TokenStore
  from data_pipeline.training_sequences import SequenceBuilder

  store = TokenStore(store_path)
  out = {}
  for on in (False, True):
    with config.unlocked():
      config.data.rgb_evidence = on
    builder = SequenceBuilder(store, SequenceRecipe.from_config(config), seed=0)
    n = len(builder.usable_clips)
    rates, with_evidence = [], 0
    for r in range(repeats):
      c0 = time.process_time()
      for i in range(examples):
        clip = int(builder.usable_clips[i % n])
        plan = builder.plan(r, i, clip)
        builder.build(plan, clip)
        with_evidence += builder.rgb_evidence_pair(plan, clip) is not None
      rates.append(examples / max(time.process_time() - c0, 1e-9))
    key = "on" if on else "off"
    out[f"sequences_per_cpu_s_evidence_{key}"] = statistics.median(rates)
    out[f"share_with_evidence_{key}"] = with_evidence / (examples * repeats)
  out["queries"] = evidence_queries(builder, examples)  # the last builder: data.rgb_evidence on
  return out


def main(_):
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.tokenizer import load_codec

  config = cli.load_config_file(FLAGS.config)
  spec = config.sequence.modalities["rgb"]
  codec = (
    ReferenceCodec("rgb", spec.n_codes, spec.codebook_size, config.sequence.patch_size)
    if FLAGS.codec == "reference"
    else load_codec(FLAGS.codec)
  )
  out = store_side(config, FLAGS.clips, FLAGS.render_clips, codec)
  print(
    f"store side: {out['render_pairs']} pairs, Gamma {out['render_ms_per_pair']:.1f} ms/pair "
    f"({out['render_cpu_ms_per_pair']:.1f} ms CPU), RGB codec {out['encode_ms_per_pair']:.1f} ms/pair"
  )
  if FLAGS.store:
    out.update(loader_side(config, FLAGS.store, FLAGS.examples, FLAGS.repeats))
    per_seq_ms = {k: 1e3 / out[f"sequences_per_cpu_s_evidence_{k}"] for k in ("off", "on")}
    out["loader_render_instead_ratio"] = (
      per_seq_ms["on"] + out["render_cpu_ms_per_pair"] + out["encode_ms_per_pair"]
    ) / per_seq_ms["on"]
    print(
      f"loader: {out['sequences_per_cpu_s_evidence_off']:.0f} sequences per CPU-second without evidence, "
      f"{out['sequences_per_cpu_s_evidence_on']:.0f} with ({100 * out['share_with_evidence_on']:.0f}% of them "
      f"carry rendered evidence); rendering in the loader instead would make each sequence "
      f"{out['loader_render_instead_ratio']:.0f}x as expensive"
    )
    q = out["queries"]
    print(
      f"queries: {100 * q['share_with_evidence']:.0f}% of sequences carry evidence; in those, of "
      f"{q['num_patches']} target RGB patches {q['evidence_patches']:.1f} are rendered evidence and "
      f"{q['target_queries']:.1f} are asked, {q['queries_next_to_evidence']:.1f} of them next to a rendered patch "
      f"({100 * q['query_share_next_to_evidence']:.0f}% of target queries, "
      f"{100 * q['rgb_token_share_next_to_evidence']:.0f}% of every supervised RGB patch)"
    )
  out["load_average"] = os.getloadavg()[0]
  print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in out.items()}))


if __name__ == "__main__":
  cli.run(main)
