"""The simulator's step types: what a step takes (StepItem, PartialItem, PointPrompt), what
it builds before sampling (PreparedStep, PartialPrompt) and what it returns (StepResult,
PartialStepResult). Plain data, so every pathway module imports them and none imports another."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from geometry import Conditioning, RgbEvidence
from p3sim_jax.sampling import SampleResult
from p3sim_jax.sequence import Prompt
from p3sim_jax.simulator.frame import Frame
from p3sim_jax.simulator.prompt import SlotLayout, StepPrompt


@dataclasses.dataclass
class StepResult:
  """One step's prediction. Sample-leading arrays have S = num_samples rows."""

  rgb: np.ndarray  # (S, H, W, 3) float32 in [0, 1]
  depth: np.ndarray  # (S, H, W) float32 z-depth (0 = none)
  seg: np.ndarray | None  # (H, W) int32 target labels (None: the source had none)
  target_pose: np.ndarray  # (4, 4)
  conditioning: Conditioning  # Gamma's output for this step
  prompt: StepPrompt  # the prompt, its layout, masks and per-segment patch counts
  rgb_codes: np.ndarray  # (S, G, G, n_rgb) int32 sampled target RGB codes
  depth_codes: np.ndarray  # (S, G, G, n_depth) int32 target depth codes (evidence + sampled)
  samples: SampleResult  # the sampler's raw output for this step's rows (tokens, logprobs, timings)
  timings: dict  # seconds: geometry, labels (this step); encode, sample, decode (its whole batch); batch (B)

  def frame(self, sample: int = 0, K: np.ndarray | None = None) -> Frame:
    """The predicted frame of one sample (the next step's source)."""
    return Frame(self.rgb[sample], self.depth[sample], K, self.target_pose, self.seg)


@dataclasses.dataclass(frozen=True)
class Observation:
  """An observed frame and its objects' world motions from its time to a step's target
  ({label: SE(3)}, absent labels unknown; None: a static scene): the frame that
  composite_fallback="splat" splats into the target (geometry.splat_fallback)."""

  frame: Frame
  motions: dict | None = None


@dataclasses.dataclass(frozen=True)
class StepItem:
  """One step of a batch (`Simulator.step_many`): the arguments of `Simulator.step`."""

  source: Frame
  target_pose: np.ndarray
  motions: dict | None = None
  key: Any = 0  # int seed or scalar PRNG key
  anchor_rgb: np.ndarray | None = None
  conditioning: Conditioning | None = None
  # What composite_fallback="splat" splats. None: the source frame, with the step's motions. A
  # rollout's later sources are Psi's frames (pixels and depth partly predicted): it passes its
  # observed first frame, with the motions since.
  observation: Observation | None = None


@dataclasses.dataclass
class PreparedStep:
  """A step up to its prompt (`Simulator.prepare`): what `step` then samples."""

  source: Frame  # the checked source frame
  target_pose: np.ndarray  # (4, 4)
  motions: dict | None
  conditioning: Conditioning  # Gamma's output
  prompt: StepPrompt
  sample_key: jax.Array  # the key `step` samples with
  timings: dict  # seconds: geometry (this step), encode (its whole batch)
  # Gamma's RGB under the config's evidence rule, when the step renders RGB (its prompt's
  # rgb_sparse and the composite readout both use it)
  rgb_evidence: RgbEvidence | None = None
  observation: Observation | None = None  # StepItem.observation resolved (None there: the source, the step's motions)


@dataclasses.dataclass(frozen=True)
class PointPrompt:
  pixels: np.ndarray  # (N, 2) float (x, y) source pixel coordinates (x = column)
  displacements: np.ndarray  # (N, 3) world-frame 3D displacement, source -> target


@dataclasses.dataclass(frozen=True)
class PartialItem:
  """One step of a partial-dynamics batch (`PartialDynamics.step_many`): the arguments of
  `PartialDynamics.step`."""

  source: Frame
  target_pose: np.ndarray
  known: dict | None = None  # {label: SE(3)} of the labels whose motion is given
  points: PointPrompt | None = None
  key: Any = 0  # int seed or scalar PRNG key
  deformable: tuple = ()
  context_keep: np.ndarray | None = None  # (G, G) bool source patches shown (None: all)
  conditioning: Conditioning | None = None
  sample_flow: bool | None = None  # None: the PartialDynamics' own
  observation: Observation | None = None  # as StepItem's (a partial rollout passes its first frame)


@dataclasses.dataclass
class PartialPrompt:
  prompt: Prompt
  layout: SlotLayout
  flow_evidence: np.ndarray  # (G, G) bool: flow patches given (known motion or point prompts)
  depth_evidence: np.ndarray  # (G, G) bool
  flow_query: np.ndarray  # (G, G) bool: flow patches Psi samples
  depth_query: np.ndarray
  counts: dict
  rgb_evidence: np.ndarray | None = None  # (G, G) bool: target-RGB patches given (Gamma's render)


@dataclasses.dataclass
class PartialStepResult:
  rgb: np.ndarray  # (S, H, W, 3)
  depth: np.ndarray  # (S, H, W)
  flow: np.ndarray  # (S, H, W, 2) source grid: given where flow_known, sampled elsewhere
  seg: np.ndarray | None  # (S, H, W) target labels (source labels moved by each sample's flow)
  flow_known: np.ndarray  # (H, W) bool: pixels whose motion was given
  conditioning: Conditioning  # Gamma's output for the known motions (before the point prompts)
  prompt: PartialPrompt
  known: dict  # the motions that were given (background included)
  points: PointPrompt | None
  target_pose: np.ndarray
  samples: SampleResult
  timings: dict

  def frame(self, sample: int = 0, K=None) -> Frame:
    return Frame(
      self.rgb[sample], self.depth[sample], K, self.target_pose, None if self.seg is None else self.seg[sample]
    )
