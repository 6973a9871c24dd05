"""The flags experiments.preprocess and experiments.preprocess_ray share (defined on import: only
those two import this module)."""

from absl import flags

from experiments import cli

CONFIG = cli.define_config("data_cpu")
CLIPS = flags.DEFINE_string("clips", None, "directory of clips (data_pipeline.clip_format)", required=True)
OUT = flags.DEFINE_string("out", None, "token store path or URL (default: config.data.store)")
CODEC = flags.DEFINE_multi_string("codec", [], "MODALITY=DIR | MODALITY=reference | MODALITY=none")
SHARD = flags.DEFINE_string("shard", None, "i/n: this process writes clips i, i+n, ... (default: 0/1)")
JAX_DISTRIBUTED = flags.DEFINE_bool(
  "jax-distributed", False, "call jax.distributed.initialize() and shard by JAX process index"
)
SKIP_BAD = flags.DEFINE_bool("skip-bad", False, "log and count unreadable clips instead of stopping")
VERIFY = flags.DEFINE_bool(
  "verify", False, "re-read every complete clip of this shard (checksums, digests) and rewrite the damaged ones"
)
MAX_FRAMES = flags.DEFINE_integer("max-frames", None, "frames kept per clip (default: the longest clip)")
BATCH = flags.DEFINE_integer("batch", 16, "frames per codec call")
FIGURE = flags.DEFINE_string(
  "sequence-figure",
  None,
  "when the index is written, draw 8 training sequences of the config's length from the store into this PNG",
)
