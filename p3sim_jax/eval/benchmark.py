"""What the runner needs from a benchmark: item names, a loader per name, and where each
item's prediction lives inside a predictions folder."""

from __future__ import annotations

from typing import Protocol

from p3sim_jax.eval.items import EvalItem


class BenchmarkError(ValueError):
  """A benchmark folder (or one item in it) that does not follow its format; names it."""


class Benchmark(Protocol):
  name: str

  def item_names(self) -> list[str]:
    """Every item, sorted; listing must not load the items (a corrupt one fails in `load`)."""

  def load(self, name: str) -> EvalItem:
    """The item, validated; raises (naming the item) when it is missing or corrupt."""

  def prediction_file(self, name: str) -> str:
    """Relative path of the item's predicted image inside a predictions folder."""
