"""The simulator as a predictor of the evaluation harness (docs/interfaces.md "## Evaluation").

    predictor = SimulatorPredictor(simulator)          # name "p3sim"
    predictor = make_predictor("p3sim", config=rollout_config, make_reference=ReferenceCodec)  # p3sim_predictor

One step from source view 0 to the target camera: Gamma from view 0 (or, for a static
scene with several views, from the scene memory after integrating every view, view 0
last), then the
pathway of Simulator.step; items whose motion is partly unknown (a source label without a
motion, or point displacements) go through PartialDynamics (the undriven flow sampled,
labels moved by it). Items at another (square) resolution are resampled to the
model's (K scaled with the image) and the prediction back. The sample key is derived
from the item's name, so a rerun reproduces every image. `predict_many` predicts several
items in one batched step (Simulator.step_many), each exactly as `predict` would.

`diagnostics(item)` (the evaluation runner calls it after `predict`, with the ground truth):
Psi's teacher-forced NLL and accuracy of the item's true target codes under the prompt the
prediction was sampled from, beside the copy prior, chance and the codec
(p3sim_jax/eval/diagnostics.py): one extra forward pass per item. A low NLL with a bad
picture says sampling went astray; an NLL near chance says the model does not know.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from geometry import SceneMemory
from p3sim_jax.eval.image_io import resize_nearest, resize_rgb, scale_intrinsics
from p3sim_jax.eval.items import ItemError, Prediction, PredictorInput
from p3sim_jax.simulator.frame import check_frame
from p3sim_jax.simulator.types import StepItem


def _is_partial(inputs: PredictorInput, seg) -> bool:
  """Point displacements given, or a source label without a motion (unknown dynamics)."""
  if inputs.point_displacements is not None:
    return True
  if inputs.motions is None or seg is None:
    return False
  return bool(set(int(v) for v in np.unique(seg)) - set(inputs.motions))


class SimulatorPredictor:
  def __init__(self, simulator, *, seed: int = 0, name: str = "p3sim", diagnose: bool = True):
    self.simulator, self.seed, self.name, self.diagnose = simulator, int(seed), name, bool(diagnose)
    self._partial = None  # PartialDynamics, made on the first partial item
    self._last = {}  # item name -> StepResult (None: not diagnosed) of the latest predictions, for `diagnostics`
    self._forcer = None

  def _partial_step(self, source, inputs: PredictorInput, K, scale: float, key: int):
    from p3sim_jax.simulator.partial import PartialDynamics
    from p3sim_jax.simulator.types import PointPrompt

    if self._partial is None:
      self._partial = PartialDynamics(self.simulator)
    points = None
    if inputs.point_displacements is not None:
      points = PointPrompt(np.asarray(inputs.points, np.float64) * scale, np.asarray(inputs.point_displacements))
    try:
      return self._partial.step(source, inputs.target_pose, inputs.motions, points, key=key)
    except ValueError as e:
      raise ItemError(f"item {inputs.name!r}: {e}") from e

  def partial_step(self, inputs: PredictorInput):
    """(source Frame, PartialStepResult), both at the model's resolution: what `predict` runs
    for a partial item (a source label without a motion, or point displacements); diagnostics."""
    source, K, s, _, key = self._prepare(inputs)
    if not _is_partial(inputs, source.seg):
      raise ItemError(f"item {inputs.name!r}: every motion is known; not a partial-dynamics item")
    return source, self._partial_step(source, inputs, K, s, key)

  def _prepare(self, inputs: PredictorInput):
    """-> (source frame, K, scale, conditioning, key) at the model's resolution."""
    sim = self.simulator
    if inputs.source_depth is None:
      raise ItemError(
        f"item {inputs.name!r}: p3sim needs source depth (the benchmark's or a depth file); the item has none"
      )
    V, H, W, _ = inputs.source_rgb.shape
    if H != W:
      raise ItemError(f"item {inputs.name!r}: p3sim works on square images, got {H}x{W}")
    n = sim.image_size
    s = n / W
    K = scale_intrinsics(inputs.K, s, s) if n != W else np.asarray(inputs.K, np.float64)
    rgb = [resize_rgb(inputs.source_rgb[v], n, n) for v in range(V)]
    depth = [resize_nearest(inputs.source_depth[v], n, n).astype(np.float32) for v in range(V)]
    seg = None if inputs.source_seg is None else resize_nearest(inputs.source_seg, n, n).astype(np.int32)
    try:
      source = check_frame(rgb[0], depth[0], K, inputs.source_poses[0], seg, size=n)
    except ValueError as e:
      raise ItemError(f"item {inputs.name!r}: {e}") from e
    cond = None
    if V > 1 and inputs.motions is None:  # static scene: every view's geometry, view 0 last (its flow)
      memory = SceneMemory(sim.config.memory)
      colour = sim.config.renders_rgb  # the memory colours the target from every view (evidence / composite)
      for v in list(range(1, V)) + [0]:
        rgb_v = rgb[v] if colour else None
        memory.integrate(depth[v], K, inputs.source_poses[v], seg if v == 0 else None, None, rgb=rgb_v)
      cond = memory.geometrize(inputs.target_pose, inputs.motions, beyond_hidden=sim.config.beyond_hidden)
    key = (self.seed * 1_000_003 + zlib.crc32(inputs.name.encode())) % (1 << 31)
    return source, K, s, cond, key

  def _prediction(self, inputs: PredictorInput, out, pred_seg) -> Prediction:
    """A step's sample 0, back at the item's resolution."""
    H, W = inputs.source_rgb.shape[1:3]
    pred_rgb, pred_depth = out.rgb[0], out.depth[0]
    holes = ~out.conditioning.depth_valid
    if self.simulator.image_size != W:
      pred_rgb = resize_rgb(pred_rgb, H, W)
      pred_depth = resize_nearest(pred_depth, H, W)
      pred_seg = None if pred_seg is None else resize_nearest(pred_seg, H, W)
      holes = resize_nearest(holes, H, W)
    return Prediction(
      rgb=np.clip(pred_rgb, 0, 1).astype(np.float32),
      depth=pred_depth.astype(np.float32),
      seg=None if pred_seg is None else pred_seg.astype(np.int32),
      holes=holes,
    )

  def predict(self, inputs: PredictorInput) -> Prediction:
    [out] = self.predict_many([inputs])
    if isinstance(out, Exception):
      raise out
    return out

  def predict_many(self, inputs: Sequence[PredictorInput], *, pad_to: int | None = None) -> list:
    """Predictions (or the Exception of each item that failed) of several items: every item
    with known motions is one step of a single `Simulator.step_many` call (padded to `pad_to`
    prompts, so a short last batch reuses the compiled shapes); partly unknown motions go
    through PartialDynamics one at a time. Item i's prediction is what `predict` gives for it."""
    out: list = [None] * len(inputs)
    batch = []  # (index, StepItem)
    self._last = {}
    for i, inp in enumerate(inputs):
      try:
        source, K, s, cond, key = self._prepare(inp)
        if _is_partial(inp, source.seg):  # some motion unknown: the partial-dynamics pathway (flow sampled)
          res = self._partial_step(source, inp, K, s, key)
          out[i] = self._prediction(inp, res, None if res.seg is None else res.seg[0])
          self._last[inp.name] = None  # another prompt layout: not diagnosed
        else:
          batch.append((i, StepItem(source, inp.target_pose, inp.motions, key=key, conditioning=cond)))
      except Exception as e:  # that item fails, not its batch
        out[i] = e
    if batch:
      try:
        steps = self.simulator.step_many([it for _, it in batch], pad_to=pad_to)
      except Exception as e:
        steps = [e] * len(batch)
      for (i, _), res in zip(batch, steps):
        if isinstance(res, Exception):
          out[i] = res
          continue
        out[i] = self._prediction(inputs[i], res, res.seg)
        self._last[inputs[i].name] = res
    return out

  def diagnostics(self, item) -> dict | None:
    """{"metrics": flat scalars, "detail": the step's table} for the item just predicted."""
    [out] = self.diagnostics_many([item])
    if isinstance(out, Exception):
      raise out
    return out

  def diagnostics_many(self, items: Sequence) -> list:
    """`diagnostics` of several items just predicted, teacher-forced in one model call: per item
    its dict, None (not diagnosed) or the Exception it failed with (that item only). The call
    pads the prompts to the longest one, so the numbers equal one-at-a-time calls' up to
    float rounding."""
    from p3sim_jax.eval.diagnostics import StepInput, diagnose_steps, flat_metrics, step_table
    from p3sim_jax.simulator.teacher_forcing import TeacherForcer

    if not self.diagnose:
      return [None] * len(items)
    sim, n = self.simulator, self.simulator.image_size
    out: list = [None] * len(items)
    steps = []  # (index, StepInput, true depth given)
    for i, item in enumerate(items):
      try:
        if item.name not in self._last:
          raise ItemError(f"item {item.name!r}: diagnostics(item) must follow predict() of the same item")
        res = self._last.pop(item.name)
        if res is None:  # the partial-dynamics pathway: its prompt is not the step prompt scored here
          continue
        H, W = item.target_rgb.shape[:2]
        resize = (lambda x: resize_nearest(x, n, n)) if (H, W) != (n, n) else (lambda x: x)
        rgb = resize_rgb(item.target_rgb, n, n) if (H, W) != (n, n) else item.target_rgb
        depth = None if item.target_depth is None else resize(item.target_depth).astype(np.float32)
        cov = item.regions.get("covisible")
        cov = None if cov is None else resize(cov).astype(bool)
        # Without the true depth, the sampled depth stands in so RGB is scored after the same sequence.
        step = StepInput.from_prepared(res, rgb, depth, cov, depth_fill=res.depth_codes[0], name=item.name)
        steps.append((i, step, depth is not None))
      except Exception as e:  # that item fails, not the others
        out[i] = e
    if not steps:
      return out
    if self._forcer is None:
      self._forcer = TeacherForcer.from_sampler(sim.sampler)
    try:
      diagnosed = diagnose_steps(self._forcer, sim.vocab, sim.codecs, [s for _, s, _ in steps])
    except Exception as e:
      for i, _, _ in steps:
        out[i] = e
      return out
    for (i, _, true_depth), d in zip(steps, diagnosed):
      table = step_table(sim.vocab, d)
      out[i] = {"metrics": flat_metrics(table), "detail": {"teacher_forced": table, "true_depth": true_depth}}
    return out


def p3sim_predictor(config, *, workdir: str | None = None, make_reference=None) -> SimulatorPredictor:
  """The evaluation predictor "p3sim" (p3sim_jax.eval.predictors names it): the simulator of a
  rollout config (experiments/configs/rollout.py; build_simulator), Psi from `workdir` when
  given, else the config's; make_reference: the reference codec's factory (build.load_codecs)."""
  import logging

  from p3sim_jax.simulator.build import build_simulator

  if workdir:
    config = config.copy_and_resolve_references()
    with config.unlocked():
      config.workdir = workdir
  sim, step = build_simulator(config, make_reference=make_reference)
  logging.getLogger(__name__).info("p3sim predictor: Psi step %d from %s", step, config.workdir)
  return SimulatorPredictor(
    sim, seed=int(config.predictor.seed), diagnose=bool(config.predictor.get("diagnostics", True))
  )
