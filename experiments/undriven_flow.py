"""What limits p3sim on the partial cases' undriven objects (docs/results.md §2.3.1): the
flow Psi samples for the pixels of unknown motion against the truth, and the PSNR over the
undriven region when the source pixels are carried along each of five flows: Psi's (what
the simulator does, SimulatorConfig.carry_unknown), the rigid motion per object that best
explains Psi's flow, zero image motion, the objects still in the world (the warp's
assumption), and the true motion (the carry's own ceiling).

    python -m experiments.undriven_flow --data runs/val_data --workdir runs/quickstart/psi \
        --config experiments/configs/quickstart.py:rollout \
        --codec rgb=runs/quickstart/hlq_rgb/codec --codec depth=... --codec flow=... --out runs/undriven.json

--data: an `experiments.evaluate --benchmark synthetic` data folder with the partial cases
(`--config.synthetic.partial_cases=collision,deformable`). Sampled greedily, sample 0.
"""

from __future__ import annotations

import json
import os

import numpy as np
from absl import app, flags
from tqdm import tqdm

from experiments import cli

_DATA = flags.DEFINE_string("data", None, "the benchmark's data folder (with partial cases)", required=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Psi's workdir", required=True)
_CONFIG = flags.DEFINE_string("config", "experiments/configs/quickstart.py:rollout", "rollout config")
_CODEC = flags.DEFINE_multi_string("codec", [], "MODALITY=PATH codec overrides")
_OUT = flags.DEFINE_string("out", "", "JSON file for the per-item and per-case figures")

PARTIAL = ("collision", "deformable")


def main(argv):
  del argv
  from data_pipeline.clip_format import load_clip
  from data_pipeline.reference_codec import ReferenceCodec
  from p3sim_jax.eval.synthetic import SyntheticBenchmark
  from p3sim_jax.simulator.config import sampling_preset
  from p3sim_jax.simulator.predictor import p3sim_predictor
  from p3sim_jax.simulator.undriven import FLOWS, item_figures

  config = cli.load_config_file(_CONFIG.value)
  with config.unlocked():
    for spec in _CODEC.value:
      modality, _, path = spec.partition("=")
      config.codecs[modality] = path
    config.simulator.update(sampling_preset("greedy"))
  predictor = p3sim_predictor(config, workdir=_WORKDIR.value, make_reference=ReferenceCodec)
  bench = SyntheticBenchmark(_DATA.value, load_clip, target_frames=(3, -1))
  names = [n for n in bench.item_names() if n.split("/")[0] in PARTIAL]
  if not names:
    raise SystemExit(f"{_DATA.value}: no partial-case items (evaluate with --config.synthetic.partial_cases)")
  items = [item_figures(predictor, bench, n) for n in tqdm(names, desc="undriven")]
  cases = {}
  for case in PARTIAL:
    rows = [r for r in items if r["case"] == case]
    if rows:
      keys = [k for k in rows[0] if k not in ("name", "case")]
      cases[case] = {k: float(np.nanmean([r[k] for r in rows])) for k in keys} | {"items": len(rows)}
  print(
    "| case | items | p3sim | carried along: "
    + " / ".join(FLOWS)
    + " | flow error px: "
    + " / ".join(FLOWS[:-1])
    + " |"
  )
  print("|---|---|---|---|---|")
  for case, c in cases.items():
    carried = " / ".join(f"{c[f'carry_{k}_psnr']:.2f}" for k in FLOWS)
    errors = " / ".join(f"{c[f'{k}_flow_error_px']:.2f}" for k in FLOWS[:-1])
    print(f"| {case} | {c['items']} | {c['p3sim_psnr']:.2f} | {carried} | {errors} |")
  if _OUT.value:  # written whole or not at all
    tmp = _OUT.value + ".tmp"
    with open(tmp, "w") as f:
      json.dump(dict(cases=cases, items=items), f, indent=1)
    os.replace(tmp, _OUT.value)


if __name__ == "__main__":
  app.run(main)
