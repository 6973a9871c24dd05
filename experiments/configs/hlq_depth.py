"""HLQ depth tokenizer: 2 codes per patch (see hlq_rgb.py for the shared settings and variants)."""

from experiments.configs.hlq_rgb import base_config


def get_config(variant: str | None = None):
  return base_config("depth", variant)
