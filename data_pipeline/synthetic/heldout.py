"""Held-out clips of the synthetic world: heldout_clip(case, index, size, frames).

Every held-out clip that evaluation, rollouts, benchmarks and simulation tasks generate comes
from one table: a case names its clip family, its SyntheticConfig overrides and the seed of
its clip 0 (clip i uses seed + i, i < CLIPS_PER_CASE). The seeds sit far from the small seeds
training clips are generated from (tests/test_world_recipe.py checks) and the cases' ranges
are disjoint. Case names: the synthetic benchmark's (p3sim_jax.eval.synthetic.CASES), its
partial-dynamics cases (p3sim_jax.eval.partial_cases.PARTIAL_CASES) and
"simulate/<task>" for experiments.simulate's tasks.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from data_pipeline.clip_format import Clip
from data_pipeline.synthetic.config import SyntheticConfig
from data_pipeline.synthetic.generate import generate_clip

# SyntheticConfig overrides of the benchmark's procedural cases; trajectory_probs in the
# order ("static", "pan", "dolly", "orbit", "mixed") of config.TRAJECTORIES.
CASE_OVERRIDES: dict[str, dict[str, Any]] = {
  "nvs": {"static_object_prob": 1.0, "trajectory_probs": (0.0, 0.25, 0.25, 0.25, 0.25)},  # camera moves
  "object": {"static_object_prob": 0.0, "trajectory_probs": (1.0, 0.0, 0.0, 0.0, 0.0)},  # objects move
  "joint": {"static_object_prob": 0.0, "trajectory_probs": (0.0, 0.25, 0.25, 0.25, 0.25)},  # both
}
CLIPS_PER_CASE = 1000  # a case's seeds: [seed, seed + CLIPS_PER_CASE)


@dataclasses.dataclass(frozen=True)
class HeldoutCase:
  family: str  # generate_clip's family
  overrides: dict[str, Any]  # SyntheticConfig fields besides size and frames
  seed: int  # seed of clip 0


def _procedural(case: str, seed: int) -> HeldoutCase:
  return HeldoutCase("procedural", CASE_OVERRIDES[case], seed)


HELDOUT_CASES: dict[str, HeldoutCase] = {
  # the synthetic benchmark's known-dynamics cases
  "nvs": _procedural("nvs", 10_000_000),
  "object": _procedural("object", 10_001_000),
  "joint": _procedural("joint", 10_002_000),
  # its partial-dynamics cases (case name = clip family)
  "collision": HeldoutCase("collision", {}, 10_500_000),
  "deformable": HeldoutCase("deformable", {}, 10_501_000),
  # experiments.simulate's tasks
  "simulate/nvs": _procedural("nvs", 30_000_000),
  "simulate/rigid": _procedural("object", 30_001_000),
  "simulate/joint": _procedural("joint", 30_002_000),
  "simulate/deformable": HeldoutCase("deformable", {}, 30_003_000),
  "simulate/collision": HeldoutCase("collision", {}, 30_004_000),
  "simulate/agents": HeldoutCase("agents", {}, 30_005_000),
  "simulate/amodal": _procedural("nvs", 30_006_000),
  "simulate/scene": _procedural("nvs", 30_007_000),
  "simulate/object": _procedural("nvs", 30_008_000),
}


def _case(case: str) -> HeldoutCase:
  if case not in HELDOUT_CASES:
    raise ValueError(f"unknown held-out case {case!r}; known: {sorted(HELDOUT_CASES)}")
  return HELDOUT_CASES[case]


def heldout_seed(case: str, index: int) -> int:
  """The seed of clip `index` of `case`; an index past CLIPS_PER_CASE would be the next case's clip."""
  if not 0 <= int(index) < CLIPS_PER_CASE:
    raise ValueError(f"held-out clip index must be in [0, {CLIPS_PER_CASE}), got {index} (case {case!r})")
  return _case(case).seed + int(index)


def heldout_config(case: str, size: int, frames: int) -> SyntheticConfig:
  return SyntheticConfig(size=size, frames=frames, **_case(case).overrides)


def heldout_clip(case: str, index: int, size: int, frames: int) -> Clip:
  """Clip `index` of held-out `case` at size x size, `frames` frames (deterministic)."""
  return generate_clip(heldout_seed(case, index), heldout_config(case, size, frames), family=_case(case).family)
