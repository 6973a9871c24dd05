"""The sequence recipe reaches partial-dynamics prompts (few flow patches, very sparse depth),
mostly through its partial_dynamics mode."""

from data_pipeline.recipe_stats import is_partial_prompt, partial_prompt_share
from data_pipeline.sequence_recipe import SequenceRecipe
from experiments.configs import tiny


def test_partial_prompts_are_in_the_training_mix():
  config = tiny.get_config()
  recipe = SequenceRecipe.from_config(config)
  stats = partial_prompt_share(recipe, samples=400)
  assert "partial_dynamics" in stats["mode_share"]
  assert stats["by_mode"]["partial_dynamics"] > 0.95  # its caps always make one
  assert 0.05 < stats["share"] < 0.5
  # Without the mode, the random keeps alone rarely do.
  with config.unlocked():
    del config.data.modes["partial_dynamics"]
  without = partial_prompt_share(SequenceRecipe.from_config(config), samples=400)["share"]
  assert without < stats["share"]


def test_is_partial_prompt_reads_the_plan():
  import numpy as np

  from data_pipeline.sequence_recipe import Plan

  segs = [("rgb", 0), ("depth", 0), ("flow", 1), ("depth", 1), ("rgb", 1)]
  plan = Plan("m", "adjacent", np.array([0, 1]), segs, np.array([64, 64, 8, 4, 64]), [])
  assert is_partial_prompt(plan, 64)
  plan.counts[2] = 40
  assert not is_partial_prompt(plan, 64)
