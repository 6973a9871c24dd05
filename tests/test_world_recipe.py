"""The reference recipe (experiments/configs/world_cpu.py): held-out seeds never trained on,
the simulator's prompts present in training at their exact layout."""

import numpy as np
import pytest

from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.synthetic.heldout import CLIPS_PER_CASE, HELDOUT_CASES
from experiments.configs import world_cpu


def _ranges(c):
  w = c.world
  cases = {f"case {name}": (case.seed, case.seed + CLIPS_PER_CASE) for name, case in HELDOUT_CASES.items()}
  return {
    "train": (w.train_seed, w.train_seed + w.train_clips),
    "heldout": (w.heldout_seed, w.heldout_seed + w.heldout_clips),
    **cases,
  }


@pytest.mark.parametrize("size", sorted(world_cpu.SIZES))
def test_no_heldout_seed_is_a_training_seed(size):
  r = _ranges(world_cpu.get_config(size))
  names = sorted(r)
  for i, a in enumerate(names):
    for b in names[i + 1 :]:
      (a0, a1), (b0, b1) = r[a], r[b]
      assert a1 <= b0 or b1 <= a0, f"seed ranges {a} {r[a]} and {b} {r[b]} overlap"


def _layout(plan):
  """[(modality, slot, count)] in sequence order."""
  return [(m, t, int(k)) for (m, t), k in zip(plan.segments, plan.counts) if k]


def test_sim_step_and_anchor_step_match_the_simulator_prompt():
  c = world_cpu.get_config("s")
  recipe = SequenceRecipe.from_config(c)
  assert not recipe.dropped
  assert recipe.mode_probs["sim_step"] >= 0.3 and recipe.mode_probs["anchor_step"] >= 0.15
  g = recipe.vocab.num_patches
  rng = np.random.default_rng(0)
  seen = {"sim_step": 0, "anchor_step": 0}
  exact = {"sim_step": 0, "anchor_step": 0}
  flow_fracs = []
  for _ in range(400):
    p = recipe.plan(rng, 8, {"rgb": True, "depth": True, "flow": True}, max_flow_gap=7)
    if p.mode not in seen:
      continue
    seen[p.mode] += 1
    lay = _layout(p)
    if p.mode == "sim_step":  # Simulator.step: I0 D0 | F01 D1 I1 (all of D1 and I1)
      head = lay[:5]
      assert [(m, t) for m, t, _ in head] == [("rgb", 0), ("depth", 0), ("flow", 1), ("depth", 1), ("rgb", 1)]
      assert [k for m, _, k in head if m != "flow"] == [g, g, g, g]
      flow_fracs.append(head[2][2] / g)
      exact[p.mode] += 1
    else:  # a rollout step with the first frame as anchor: I_a | I D | F D I
      head = lay[:6]
      assert [(m, t) for m, t, _ in head] == [
        ("rgb", 0),
        ("rgb", 1),
        ("depth", 1),
        ("flow", 2),
        ("depth", 2),
        ("rgb", 2),
      ]
      assert [k for m, _, k in head if m != "flow"] == [g, g, g, g, g]
      exact[p.mode] += 1
    assert p.frames[-1] <= 7 and np.all(np.diff(p.frames) >= 1)
  assert min(seen.values()) > 40 and exact == seen
  # Gamma's flow validity covers a few to all patches: the kept fraction spans that range
  assert min(flow_fracs) <= 0.25 and max(flow_fracs) >= 0.9


def test_quickstart_is_the_study_model_with_disjoint_seeds():
  from experiments.configs import quickstart

  c = quickstart.get_config()
  assert c.model.to_dict() == world_cpu.get_config("s").model.to_dict()  # the study's best size
  assert c.sequence.to_dict() == world_cpu.get_config("s").sequence.to_dict()
  r = _ranges(c)
  assert r["train"] == (0, quickstart.CLIPS) and r["heldout"][0] == 5_000_000
  names = sorted(r)
  for i, a in enumerate(names):
    for b in names[i + 1 :]:
      assert r[a][1] <= r[b][0] or r[b][1] <= r[a][0], (a, b)
  assert c.schedule.total_steps == c.train.steps == quickstart.STEPS
  assert c.schedule.warmup_steps + c.schedule.decay_steps < quickstart.STEPS
  for stage in ("rollout", "simulate"):  # the downstream stages rebuild exactly this model
    s = quickstart.get_config(stage)
    assert s.pretrain.model.to_dict() == c.model.to_dict() and s.pretrain.sequence.to_dict() == c.sequence.to_dict()
    assert all(v.startswith(quickstart.ROOT) for v in s.codecs.values())
  with pytest.raises(ValueError, match="quickstart stage"):
    quickstart.get_config("evaluate")


def test_makefile_quickstart_generates_the_clips_the_config_names():
  """`make quickstart` passes clip counts and seeds on the command line: keep them equal to the config's."""
  import os
  import re

  from experiments.configs import quickstart

  make = open(os.path.join(os.path.dirname(__file__), "..", "Makefile")).read()
  target = make[make.index("\nquickstart:") :].split("\n\n")[0]
  gens = re.findall(r"make_synthetic --out \$\(WORKDIR\)/(\w+) --clips (\d+)(?: --seed (\d+))?", target)
  assert sorted(gens) == sorted(
    [("clips", str(quickstart.CLIPS), ""), ("heldout_clips", str(quickstart.HELDOUT_CLIPS), "5000000")]
  )
  assert "--config $(QS_CFG)" in target and "QS_CFG = experiments/configs/quickstart.py" in make
