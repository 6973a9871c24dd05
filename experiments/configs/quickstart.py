"""The quickstart's Psi (`make quickstart`): the scaling study's model on the quickstart's clips.

    python -m experiments.pretrain --config experiments/configs/quickstart.py --workdir runs/quickstart/psi
    python -m experiments.rollout --config experiments/configs/quickstart.py:rollout --workdir runs/quickstart/psi
    python -m experiments.simulate --config experiments/configs/quickstart.py:simulate --workdir runs/quickstart/psi

Why this model: the scaling study (docs/results.md §3) found the smallest
size, world_cpu `s` (1.8M parameters), best at every budget this CPU affords, and found that
fewer than ~2M training tokens leave the held-out RGB loss near chance. So the quickstart is
the recipe itself (world_cpu.py:s: 128 px, 2048-token sequences with the simulator's own step
prompts, flow over 1-7 frames), cut to a budget that fits the quickstart's ~20 minutes:
`STEPS` steps of a smaller global batch (4 sequences: in this regime updates, not tokens per
update, are what is scarce), on a few hundred clips, with a held-out loss on clips it never
sees. Its stores hold flow relative to a still world (data.flow_reference) and Gamma's per-pair
target-RGB renders, and the simulator stages use them as
evidence with the covisible composite, the mean readout and, in partial dynamics, colour carried
along Psi's flow (world_cpu.BEST_SIMULATOR; docs/results.md §2 "Target RGB from the geometry"; the
paper's pathway: --config.simulator.rgb_evidence=none --config.simulator.composite=none
--config.simulator.composite_fallback=none --config.simulator.rgb_readout=sample
--config.simulator.carry_unknown=False, and a Psi trained with --config.data.flow_reference=image).
Stages:
  "" / "pretrain"  the pretraining config (experiments.pretrain, experiments.preprocess)
  "rollout"        experiments.rollout and evaluate's `p3sim` predictor (--config.p3sim_config)
  "simulate"       experiments.simulate
"""

from ml_collections import ConfigDict

from experiments.configs import rollout as rollout_config
from experiments.configs import simulate as simulate_config
from experiments.configs import world_cpu

ROOT = "runs/quickstart"
STEPS = 300
CLIPS = 240  # training clips (seeds 0..CLIPS-1); held-out: HELDOUT_CLIPS from seed 5,000,000
HELDOUT_CLIPS = 16


def pretrain_config() -> ConfigDict:
  c = world_cpu.get_config("s")
  c.data.store = f"{ROOT}/store"
  c.data.global_batch = 4
  c.train.update(dict(steps=STEPS, log_every=10))
  c.schedule.update(dict(total_steps=STEPS, warmup_steps=10, decay_steps=STEPS // 5))
  c.checkpoint.update(dict(every=100, keep=2))
  c.heldout.update(dict(store=f"{ROOT}/heldout_store", every=50, batches=4))
  c.world.update(dict(train_clips=CLIPS, heldout_clips=HELDOUT_CLIPS))
  return c


def _codecs() -> dict:
  return {m: f"{ROOT}/hlq_{m}/codec" for m in ("rgb", "depth", "flow")}


def get_config(stage: str | None = None) -> ConfigDict:
  stage = stage or "pretrain"
  if stage == "pretrain":
    return pretrain_config()
  if stage == "rollout":
    c = rollout_config.get_config()
    c.clip.frames = 8
  elif stage == "simulate":
    c = simulate_config.get_config()
  else:
    raise ValueError(f"unknown quickstart stage {stage!r}: pretrain, rollout or simulate")
  c.pretrain = pretrain_config()
  c.workdir = f"{ROOT}/psi"
  c.codecs.update(_codecs())
  c.simulator.update(world_cpu.BEST_SIMULATOR)
  return c
