"""Clips -> HLQ codes -> token store (resumable; split across processes).

    python -m experiments.preprocess --clips runs/quickstart/clips --out runs/quickstart/store \
        [--config experiments/configs/data_cpu.py] [--codec rgb=DIR --codec depth=DIR --codec flow=DIR] \
        [--shard i/n | --jax_distributed] [--skip_bad] [--max_frames T]

--codec MODALITY=DIR loads a trained codec (p3sim_jax.tokenizer.load_codec); MODALITY=reference
uses the training-free reference codec (the default for every modality not given);
MODALITY=none leaves the modality out. --out may be a local path or a kvstore URL (gs://...).
Prints a summary JSON as the last line.
"""
from __future__ import annotations

import json
import logging

from absl import flags
from tqdm import tqdm

from experiments import cli

CONFIG = cli.define_config("data_cpu")
flags.DEFINE_string("clips", None, "directory of clips (data_pipeline.clip_format)", required=True)
flags.DEFINE_string("out", None, "token store path or URL (default: config.data.store)")
flags.DEFINE_multi_string("codec", [], "MODALITY=DIR | MODALITY=reference | MODALITY=none")
flags.DEFINE_string("shard", None, "i/n: this process writes clips i, i+n, ... (default: JAX process index)")
flags.DEFINE_bool("jax_distributed", False, "call jax.distributed.initialize() and shard by process")
flags.DEFINE_bool("skip_bad", False, "log and count unreadable clips instead of stopping")
flags.DEFINE_integer("max_frames", None, "frames kept per clip (default: the longest clip)")
flags.DEFINE_integer("batch", 16, "frames per codec call")
FLAGS = flags.FLAGS


def build_codecs(seq_cfg, specs: list[str]) -> dict:
    from data_pipeline.reference_codec import ReferenceCodec
    choice = {m: "reference" for m in seq_cfg.modalities}
    for s in specs:
        if "=" not in s:
            raise ValueError(f"--codec {s!r}: expected MODALITY=DIR|reference|none")
        m, v = s.split("=", 1)
        if m not in seq_cfg.modalities:
            raise ValueError(f"--codec {s!r}: unknown modality {m!r} (config has {sorted(seq_cfg.modalities)})")
        choice[m] = v
    codecs = {}
    for m, v in choice.items():
        if v == "none":
            continue
        if v == "reference":
            spec = seq_cfg.modalities[m]
            codecs[m] = ReferenceCodec(m, spec.n_codes, spec.codebook_size, seq_cfg.patch_size)
        else:
            from p3sim_jax.tokenizer import load_codec
            codecs[m] = load_codec(v)
    return codecs


def main(argv):
    del argv
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from data_pipeline.preprocess import preprocess
    config = CONFIG.value
    if FLAGS.shard:
        i, n = (int(x) for x in FLAGS.shard.split("/"))
    elif FLAGS.jax_distributed:
        import jax
        jax.distributed.initialize()
        i, n = jax.process_index(), jax.process_count()
    else:
        i, n = 0, 1
    codecs = build_codecs(config.sequence, FLAGS.codec)
    logging.info("codecs: %s", {m: c.identity for m, c in codecs.items()})
    summary = preprocess(FLAGS.clips, FLAGS.out or config.data.store, codecs, config.sequence, shard=(i, n),
                         skip_bad=FLAGS.skip_bad, max_frames=FLAGS.max_frames, batch=FLAGS.batch, progress=tqdm)
    d = summary.as_dict()
    print(f"preprocess shard {i}/{n}: wrote {d['written']} clips ({d['frames']} frames, "
          f"{d['frames_per_s']:.1f} frames/s), skipped {d['skipped_complete']} complete, {d['bad_count']} bad; "
          f"index {'written' if d['index_written'] else 'pending other shards'}")
    print(json.dumps(d))


if __name__ == "__main__":
    cli.run(main)
