"""The error a mesh, rules or sizes that cannot shard raise, naming what does not fit."""

from __future__ import annotations


class ShardingConfigError(ValueError):
  pass
