"""Held-out loss inside training: the same loss on a fixed set of sequences from clips that
are never trained on, every `every` steps, logged beside the training loss.

The set is the first `batches` global batches of a loader over a held-out token store, one
set per sequence length (the curriculum's phases), built once and kept. Its clips must be
disjoint from the training store's (checked by name: synthetic clip names carry their seed),
so that train and held-out curves tell memorising from generalising.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import jax
import numpy as np

from p3sim_jax.parallel import logical
from p3sim_jax.train.loss import shift_targets
from p3sim_jax.train.state import TrainSetup
from p3sim_jax.train.step import batch_shardings, make_loss_fn


def check_disjoint(train_names, heldout_names, what: str = "held-out store") -> None:
  """Fail if any held-out clip is also a training clip."""
  shared = sorted(set(train_names) & set(heldout_names))
  if shared:
    raise ValueError(
      f"the {what} shares {len(shared)} clips with the training store (e.g. {shared[:3]}): held-out clips "
      f"must come from seeds never trained on"
    )


class HeldoutSet:
  """Fixed held-out batches per sequence length, from `make_loader(length)` (an iterator of
  global batch dicts, as the training loader)."""

  def __init__(self, make_loader: Callable[[int], Iterator[dict]], batches: int):
    if int(batches) < 1:
      raise ValueError(f"held-out batches must be >= 1, got {batches}")
    self._make_loader, self.num_batches = make_loader, int(batches)
    self._cache: dict[int, list[dict]] = {}

  def batches(self, seq_len: int) -> list[dict]:
    if seq_len not in self._cache:
      it = self._make_loader(seq_len)
      self._cache[seq_len] = [next(it) for _ in range(self.num_batches)]
      close = getattr(it, "close", None)
      if close is not None:
        close()
    return self._cache[seq_len]


def make_eval_fn(setup: TrainSetup, ce_chunk: int):
  """jit(params, batch) -> loss sums (nll, weight, per type) of one batch, no gradient."""
  loss_fn = make_loss_fn(setup, 0.0, ce_chunk)

  def eval_fn(params, batch):
    with logical.axis_rules(setup.mesh, setup.rules):
      targets, weights, types = shift_targets(batch)
      data = dict(
        tokens=batch["tokens"],
        positions=batch["positions"],
        modality=batch["modality"],
        targets=targets,
        weights=weights,
        types=types,
      )
      return loss_fn(params, data)[1]

  return jax.jit(eval_fn, in_shardings=(setup.state_shardings["params"], batch_shardings(setup)))


def evaluate(eval_fn, params, batches: list[dict], type_names) -> dict[str, float]:
  """{"heldout/loss": mean NLL per supervised token, "heldout/loss/<type>": ...} over `batches`."""
  sums = None
  for b in batches:
    s = jax.device_get(eval_fn(params, b))
    sums = s if sums is None else jax.tree.map(np.add, sums, s)
  out = {"heldout/loss": float(sums["nll"] / max(float(sums["weight"]), 1.0))}
  for i, name in enumerate(type_names):
    w = float(sums["per_type_weight"][i])
    if w > 0:
      out[f"heldout/loss/{name}"] = float(sums["per_type_nll"][i] / w)
  return out
