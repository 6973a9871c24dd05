"""Multi-step rollout of the P3Sim simulator on a synthetic clip (or any clip directory).

    python -m experiments.rollout --config experiments/configs/rollout.py --workdir runs/tiny \
        [--config.clip.case=object] [--config.codecs.rgb=runs/hlq_rgb/codec] [--out DIR]

Loads Psi from the pretraining workdir (latest checkpoint) and the codecs
(p3sim_jax.simulator.build), then (p3sim_jax.simulator.clip_rollouts) predicts clip frames stride, 2*stride, ... from frame 0, with the clip's ground-truth cameras and
object motions as the requested 3D changes; every prediction is fused into the scene
memory, so each step's conditioning comes from all frames so far. Writes to --out:
  rollout.png    one row per step: source | Gamma's sparse depth | flow | prediction |
                 predicted depth | ground truth
  samples_stepN.png  with --config.rollout.samples=S > 1: the S samples of step N and the truth
  metrics.json   per-step PSNR (and the forward-warp baseline's), evidence patch counts, timings,
                 and the teacher-forced diagnostics of each step's prompt (`teacher_forced`: NLL and
                 accuracy of the true frame's codes, the copy prior, chance, the codec; by split)
The last stdout line is metrics.json's summary as one JSON object.

Several trajectories: --config.clip.count=N held-out clips and/or --config.rollout.futures=F
independent futures of each; --config.batch_items=B of them step together in one batched
simulator step (Simulator.step_many). Each then writes the files above into
--out/<clip>[_future<f>] when it is done, and the last line lists their summaries.

The same simulator is the evaluation predictor "p3sim" (p3sim_jax.simulator.predictor):
    python -m experiments.evaluate --benchmark synthetic --data runs/eval/synthetic_data \
        --predictor p3sim --config.p3sim_workdir=runs/tiny --out runs/eval/synthetic_p3sim
"""

from __future__ import annotations

import json
import logging
import os
import time

from absl import flags

from experiments import cli
from experiments.logging_filters import QuietLibraries

CONFIG = None  # flags are defined only when run as a program: importing this module (tests
# do) must not clash with another entry point's --config


def _define_flags():
  global CONFIG
  CONFIG = cli.define_config("rollout")
  flags.DEFINE_string("workdir", None, "Pretraining workdir (overrides config.workdir).")
  flags.DEFINE_string("out", None, "Output folder (overrides config.out).")


log = logging.getLogger("rollout")


def load_rollout_clip(config):
  from data_pipeline.clip_format import load_clip
  from data_pipeline.synthetic.heldout import heldout_clip, heldout_seed
  from p3sim_jax.eval.synthetic import CASES

  c = config.clip
  if c.path:
    return load_clip(c.path), os.path.basename(os.path.normpath(c.path))
  if c.case not in CASES:
    raise ValueError(f"clip.case must be one of {sorted(CASES)}, got {c.case!r}")
  size = int(config.pretrain.sequence.image_size)
  frames = max(int(c.frames), 1 + int(config.rollout.steps) * int(config.rollout.stride))
  seed = heldout_seed(c.case, int(c.index))
  log.info("generating held-out synthetic clip (%s, seed %d, %d px, %d frames)", c.case, seed, size, frames)
  clip = heldout_clip(c.case, int(c.index), size, frames)
  return clip, f"{c.case}_{int(c.index):03d}"


def _rollout_clips(config) -> list:
  """[(clip, name)]: config.clip.count held-out clips from config.clip.index (or the clip at clip.path)."""
  count = int(config.clip.get("count", 1))
  if count < 1:
    raise ValueError(f"clip.count must be >= 1, got {count}")
  if config.clip.path:
    if count != 1:
      raise ValueError("clip.path names one clip: clip.count must be 1")
    return [load_rollout_clip(config)]
  out = []
  for k in range(count):
    c = config.copy_and_resolve_references()
    with c.unlocked():
      c.clip.index = int(config.clip.index) + k
    out.append(load_rollout_clip(c))
  return out


def rollout(config, out_dir: str) -> dict:
  """Roll out config.clip.count clips x config.rollout.futures independent futures each
  (p3sim_jax.simulator.clip_rollouts.roll_out_clips)."""
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.simulator.build import build_simulator
  from p3sim_jax.simulator.clip_rollouts import roll_out_clips

  t_start = time.time()
  sim, ckpt_step = build_simulator(config, make_reference=ReferenceCodec)
  return roll_out_clips(sim, ckpt_step, _rollout_clips(config), config, out_dir, t_start=t_start)


def main(argv) -> None:
  del argv
  logging.getLogger().setLevel(logging.INFO)
  for h in logging.getLogger().handlers:
    h.addFilter(QuietLibraries())
  config = CONFIG.value
  with config.unlocked():
    cli.set_if_given(config, "workdir", flags.FLAGS.workdir)
    cli.set_if_given(config, "out", flags.FLAGS.out)
  out = config.out or os.path.join(config.workdir, f"rollout_{config.clip.case}_{int(config.clip.index):03d}")
  summary = rollout(config, out)
  print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
  _define_flags()
  cli.run(main)
