"""Held-out clips (data_pipeline/synthetic/heldout.py): one table of cases, seeds pinned."""

import numpy as np
import pytest

from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.heldout import (
  CASE_OVERRIDES,
  CLIPS_PER_CASE,
  HELDOUT_CASES,
  heldout_clip,
  heldout_config,
  heldout_seed,
)
from experiments import simulate
from p3sim_jax.eval.partial_cases import PARTIAL_CASES
from p3sim_jax.eval.synthetic import CASES


def test_seeds_are_the_ones_clips_were_always_generated_from():
  # Changing one re-draws a benchmark: every earlier score stops being comparable.
  assert [heldout_seed(c, 0) for c in CASES] == [10_000_000, 10_001_000, 10_002_000]
  assert [heldout_seed(c, 7) for c in PARTIAL_CASES] == [10_500_007, 10_501_007]
  assert [heldout_seed(f"simulate/{t}", 3) for t in simulate.TASKS] == [30_000_003 + 1000 * k for k in range(9)]
  assert simulate.task_seed("agents", 2) == 30_005_002


def test_the_table_covers_every_user_and_its_ranges_are_disjoint():
  names = list(CASES) + list(PARTIAL_CASES) + [f"simulate/{t}" for t in simulate.TASKS]
  assert sorted(HELDOUT_CASES) == sorted(names)
  assert all(HELDOUT_CASES[c].family == "procedural" for c in CASES)
  assert all(HELDOUT_CASES[c].family == c for c in PARTIAL_CASES)  # a partial case is named by its family
  starts = sorted(case.seed for case in HELDOUT_CASES.values())
  assert all(b - a >= CLIPS_PER_CASE for a, b in zip(starts, starts[1:]))
  with pytest.raises(ValueError, match="unknown held-out case 'rigid'"):
    heldout_seed("rigid", 0)


def test_overrides_and_configs():
  assert CASE_OVERRIDES["nvs"] == {"static_object_prob": 1.0, "trajectory_probs": (0.0, 0.25, 0.25, 0.25, 0.25)}
  assert CASE_OVERRIDES["object"] == {"static_object_prob": 0.0, "trajectory_probs": (1.0, 0.0, 0.0, 0.0, 0.0)}
  assert CASE_OVERRIDES["joint"] == {"static_object_prob": 0.0, "trajectory_probs": (0.0, 0.25, 0.25, 0.25, 0.25)}
  assert heldout_config("simulate/rigid", 32, 3) == SyntheticConfig(size=32, frames=3, **CASE_OVERRIDES["object"])
  assert heldout_config("deformable", 32, 3) == SyntheticConfig(size=32, frames=3)


@pytest.mark.parametrize("case", ["joint", "collision"])
def test_heldout_clip_is_generate_clip_of_its_seed_config_and_family(case):
  got = heldout_clip(case, 2, 16, 2)
  want = generate_clip(heldout_seed(case, 2), heldout_config(case, 16, 2), family=HELDOUT_CASES[case].family)
  assert got.meta == want.meta and got.meta["seed"] == heldout_seed(case, 2)
  for field in ("rgb", "depth", "seg", "K", "poses", "object_poses", "flow", "flow_valid"):
    np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)


@pytest.mark.parametrize("index", [-1, CLIPS_PER_CASE])
def test_an_index_outside_the_case_range_is_an_error(index):
  with pytest.raises(ValueError, match="held-out clip index"):
    heldout_seed("nvs", index)
