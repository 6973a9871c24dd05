"""Does Psi use its conditioning? Teacher-forced NLL and top-1 accuracy of held-out targets.

    python -m experiments.diagnose --config.workdir=runs/tiny --config.clips=runs/eval/synthetic_data \
        --config.codecs.rgb=runs/hlq_rgb/codec --config.codecs.depth=runs/hlq_depth/codec \
        --config.codecs.flow=runs/hlq_flow/codec [--config.out=DIR]

For every step pair of every held-out clip (source frame 0 -> targets 3 and -1, and every
adjacent pair; configs/diagnose.py; p3sim_jax.simulator.clip_diagnostics), the step
prompt is built exactly as the simulator builds it (Simulator.prepare: Gamma from the
source frame, the codecs, the prompt layout), the true target codes are appended in the prompt's query order and Psi scores
them in one forward pass (batched over `batch` pairs). Rows: modality x split (all,
covisible, disoccluded, gamma_empty); columns: tokens, Psi's NLL and accuracy, the copy
prior's, chance's NLL and the codec's reproduce rate (p3sim_jax/eval/diagnostics.py says
exactly what each is). Writes to --config.out (default WORKDIR/diagnose):
  diagnose.json   the tables per group (all, from_source, adjacent, case:<name>) and per pair
  diagnose.png    bar charts of the same
and prints the tables; the last stdout line is a JSON summary.
"""

from __future__ import annotations

import json
import logging
import os
import time

from experiments import cli

CONFIG = None


def _define_flags():
  global CONFIG
  CONFIG = cli.define_config("diagnose")


log = logging.getLogger("diagnose")


def resolve_pretrain(config):
  """The run's own config from WORKDIR/config.json (when asked and present), else config.pretrain."""
  from ml_collections import ConfigDict

  from p3sim_jax.train import run_config

  path = os.path.join(config.workdir, run_config.FILE)
  if not (config.pretrain_from_workdir and os.path.isfile(path)):
    return config.pretrain
  try:
    with open(path) as f:
      full = json.load(f)["full"]
  except (ValueError, KeyError, OSError) as e:
    raise ValueError(f"{path} is not a pretraining config file ({e})") from e
  log.info("model and sequence config from %s", path)
  return ConfigDict(full)


def find_clips(root: str, cases: str = "", max_clips: int = 0) -> list[tuple[str, str]]:
  """[(case, clip dir)]: ROOT a clip, a folder of clips, or the benchmark's ROOT/<case>/<clip>."""
  from data_pipeline.clip_format import is_clip_dir, list_clips
  from p3sim_jax.eval.synthetic import CASES

  if not root or not os.path.isdir(root):
    raise FileNotFoundError(f"clips: {root!r} is not a directory (give --config.clips=DIR)")
  if is_clip_dir(root):
    return [("clips", root)]
  keep = [c for c in cases.split(",") if c] or None
  if keep and set(keep) - set(CASES):
    raise ValueError(f"cases must be among {CASES}, got {keep}")
  found = []
  for case in CASES:
    if keep and case not in keep:
      continue
    d = os.path.join(root, case)
    if os.path.isdir(d):
      dirs = list_clips(d)
      found += [(case, p) for p in (dirs[:max_clips] if max_clips else dirs)]
  if not found:
    dirs = list_clips(root)
    found = [("clips", p) for p in (dirs[:max_clips] if max_clips else dirs)]
  if not found:
    raise FileNotFoundError(f"no clips in {root!r} (nor in {root}/{{{','.join(CASES)}}}/)")
  return found


def diagnose(config, out_dir: str) -> dict:
  """The diagnostics of config.clips (p3sim_jax.simulator.clip_diagnostics.diagnose_clips)."""
  from data_pipeline.clip_format import load_clip
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.simulator.build import build_simulator
  from p3sim_jax.simulator.clip_diagnostics import diagnose_clips

  t_start = time.time()
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.pretrain = resolve_pretrain(config)
  clips = find_clips(config.clips, config.cases, int(config.max_clips))
  sim, ckpt_step = build_simulator(config, make_reference=ReferenceCodec)
  return diagnose_clips(sim, ckpt_step, clips, load_clip, config, out_dir, t_start=t_start)


def main(argv) -> None:
  del argv
  logging.getLogger().setLevel(logging.INFO)
  from experiments.logging_filters import QuietLibraries

  for h in logging.getLogger().handlers:
    h.addFilter(QuietLibraries())
  config = CONFIG.value
  out = config.out or os.path.join(config.workdir, "diagnose")
  summary = diagnose(config, out)
  print(json.dumps(summary, sort_keys=True))


if __name__ == "__main__":
  _define_flags()
  cli.run(main)
