"""The shared `sequence` and `data` config sections (the model's language and its loader).

Model configs import these so that the vocabulary, positions and batches agree:

    from experiments.configs import common_sequence as cs
    c.sequence = cs.sequence_config(image_size=256, length=4096)
    c.data = cs.data_config(store="gs://bucket/store", global_batch=512)
    c.model.vocab_size, c.model.num_token_types = cs.vocab_fields(c.sequence)

The same `data` section works at 4096 and 8192 (the curriculum): (mode, frame count)
pairs that cannot fill a length exactly are skipped at that length (logged), and a mode
with none left fails with its name. Presets checked in tests: 256 px at 4096 and 8192,
128 px at 1024, 64 px at 256.
"""

from __future__ import annotations

from ml_collections import ConfigDict

# The section builders are library code (data_pipeline/config_sections.py documents every
# field); config files and tests use them through this module.
from data_pipeline.config_sections import data_config, keep_caps, sequence_config, vocab_fields

__all__ = ["data_config", "get_config", "keep_caps", "sequence_config", "vocab_fields"]


def get_config() -> ConfigDict:
  """256 px, 4096 tokens: the paper's sequence (use data_cpu.py on this machine)."""
  c = ConfigDict()
  c.sequence = sequence_config()
  c.data = data_config()
  return c
