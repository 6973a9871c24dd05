"""The predictor interface and the baselines that give every table its floor.

A predictor maps a `PredictorInput` (source view(s), optional depth, K, source and target
cameras, optional object labels and motions) to a `Prediction` (target rgb, and depth /
labels when it has them). Anything with a `name` and a `predict(inputs)` method is one; the
simulator is one more, named here by its factory's module path and imported only when it is
made (`make_predictor("p3sim", config=rollout_config, ...)`): eval sits below the simulator
and never imports it. Others register a factory:

    from p3sim_jax.eval import predictors
    predictors.register("mine", lambda **kw: MyPredictor(**kw))

A predictor may also have `predict_many(inputs, pad_to=B)` -> one Prediction (or the
Exception that item raised) per input: the evaluation runner then hands it batches of
`batch_items` items (p3sim: one batched simulator step per batch).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from geometry.forward_warp import forward_warp
from p3sim_jax.eval.items import ItemError, Prediction, PredictorInput


class Predictor(Protocol):
  name: str

  def predict(self, inputs: PredictorInput) -> Prediction: ...


class BatchPredictor(Predictor, Protocol):
  def predict_many(self, inputs: Sequence[PredictorInput], *, pad_to: int | None = None) -> list: ...


class CopySource:
  """Predict the (primary) source image unchanged: the floor for any camera / object change."""

  name = "copy_source"

  def predict(self, inputs: PredictorInput) -> Prediction:
    return Prediction(
      rgb=inputs.source_rgb[0].astype(np.float32),
      seg=inputs.source_seg,
      depth=None if inputs.source_depth is None else inputs.source_depth[0],
    )


class ForwardWarp:
  """Depth-based forward warping with z-buffered splatting; holes left black, filled from
  the nearest pixel, or filled from the background side of each hole (`forward_warp`).

  Needs source depth (the benchmark's, a depth file beside the item, or exact synthetic
  depth); an item without depth is an error for this predictor (reported, not skipped).
  """

  def __init__(self, fill: str = "none", z_tol: float = 0.03):
    self.fill, self.z_tol = fill, z_tol
    self.name = {"none": "warp_holes", "nearest": "warp_filled", "background": "warp_bgfill"}[fill]

  def predict(self, inputs: PredictorInput) -> Prediction:
    if inputs.source_depth is None:
      raise ItemError(f"item {inputs.name!r}: {self.name} needs source depth, the item has none")
    r = forward_warp(
      inputs.source_rgb,
      inputs.source_depth,
      inputs.K,
      inputs.source_poses,
      inputs.target_pose,
      seg=inputs.source_seg,
      motions=inputs.motions,
      fill=self.fill,
      z_tol=self.z_tol,
    )
    return Prediction(rgb=r.rgb, depth=r.depth, seg=r.seg, holes=r.holes)


_REGISTRY: dict[str, Callable[..., Predictor]] = {
  "copy_source": CopySource,
  "warp_holes": lambda **kw: ForwardWarp(fill="none", **kw),
  "warp_filled": lambda **kw: ForwardWarp(fill="nearest", **kw),
  "warp_bgfill": lambda **kw: ForwardWarp(fill="background", **kw),
}


# Predictors of the packages above eval, as 'module:factory' (imported by make_predictor).
_BY_PATH = {"p3sim": "p3sim_jax.simulator.predictor:p3sim_predictor"}


def register(name: str, factory: Callable[..., Predictor]) -> None:
  """Make `--predictor NAME` build `factory(**kwargs)`."""
  _REGISTRY[name] = factory


def available() -> list[str]:
  return sorted(set(_REGISTRY) | set(_BY_PATH))


def make_predictor(name: str, **kwargs) -> Predictor:
  """A registered predictor, or 'module.path:factory' for one defined elsewhere."""
  if name in _REGISTRY:
    return _REGISTRY[name](**kwargs)
  name = _BY_PATH.get(name, name)
  if ":" in name:
    import importlib

    module, _, attr = name.partition(":")
    return getattr(importlib.import_module(module), attr)(**kwargs)
  raise ValueError(f"unknown predictor {name!r}; available: {available()} or 'module:factory'")
