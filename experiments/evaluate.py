"""Offline evaluation on SEVA-style scenes, 3DEditBench items or the synthetic benchmark.

    python -m experiments.evaluate --benchmark synthetic --data runs/eval/synthetic_data \
        --predictor warp_filled --out runs/eval/synthetic_warp_filled
    python -m experiments.evaluate --benchmark seva --data /data/seva/re10k --views 1 \
        --predictions my_model_out/ --out runs/eval/re10k_mine
    python -m experiments.evaluate --benchmark seva --data /data/seva/dtu --predictor warp_filled \
        --config.depth_source=estimator --config.depth_estimator=depth_anything:/models/da3 --out runs/eval/dtu
    python -m experiments.evaluate --benchmark 3deditbench --data /data/3DEditBench \
        --predictor copy_source --out runs/eval/editbench_copy --config.mask_source=sam:/ckpt/sam_vit_h.pth

Resumable (re-running with the same --out skips scored items); the last stdout line is the
aggregate as one JSON object. --predictor p3sim predicts --config.batch_items items (default 8)
per batched simulator step; each is written when its batch is done.
"""

from __future__ import annotations

import json
import logging
import os
import time

from absl import flags

from experiments import cli

_FLAGS = {}  # defined only when run as a program: tests import helpers beside other entry points


def _define_flags():
  _FLAGS["config"] = cli.define_config("evaluate")
  flags.DEFINE_enum("benchmark", None, ["seva", "3deditbench", "synthetic"], "Benchmark format.")
  flags.DEFINE_string("data", None, "Benchmark folder.")
  flags.DEFINE_string(
    "predictor", None, "Predictor to run (copy_source, warp_holes, warp_filled, warp_bgfill, p3sim, module:factory)."
  )
  flags.DEFINE_string("predictions", None, "Folder of predicted images to score instead of running a predictor.")
  flags.DEFINE_string("out", None, "Output folder.")
  flags.DEFINE_integer("views", None, "SEVA: number of input views (train_test_split_N.json).")


log = logging.getLogger("evaluate")


def ensure_synthetic_benchmark(root: str, cfg) -> None:
  """Generate the held-out synthetic clips that are not there yet (deterministic seeds)."""
  from data_pipeline.clip_format import is_clip_dir, save_clip
  from data_pipeline.synthetic.heldout import heldout_clip
  from p3sim_jax.eval.partial_cases import PARTIAL_CASES
  from p3sim_jax.eval.synthetic import CASES

  partial = [c.strip() for c in str(cfg.get("partial_cases", "")).split(",") if c.strip()]
  bad = [c for c in partial if c not in PARTIAL_CASES]
  if bad:
    raise ValueError(f"synthetic.partial_cases {bad}: known are {PARTIAL_CASES}")
  first = int(cfg.get("first_index", 0))
  todo = [
    (case, i)
    for case in list(CASES) + partial
    for i in range(first, first + cfg.clips_per_case)
    if not is_clip_dir(os.path.join(root, case, f"clip_{i:03d}"))
  ]
  t0 = time.time()
  for k, (case, i) in enumerate(todo):
    save_clip(heldout_clip(case, i, cfg.size, cfg.frames), os.path.join(root, case, f"clip_{i:03d}"))
    rate = (k + 1) / (time.time() - t0)
    log.info(
      "synthetic benchmark: clip %d/%d (%s) %.2f clips/s, ETA %.0f s",
      k + 1,
      len(todo),
      case,
      rate,
      (len(todo) - k - 1) / rate,
    )


# `--config.p3sim_<field>` flags that set SimulatorConfig.<field> (experiments/configs/evaluate.py):
# a string field is set when non-empty, a bool from "true" / "false" when non-empty, a number
# when >= 0; the defaults ("" / -1) keep the rollout config's value.
SIMULATOR_FLAGS = dict(
  rgb_evidence=str,
  composite=str,
  composite_seam=str,
  composite_fallback=str,
  rgb_readout=str,
  flow_readout=str,
  carry_unknown=bool,
  flow_static_snap=bool,
  composite_blend=float,
  hidden_gate_tol=float,
  depth_median_px=int,
)


def simulator_overrides(config) -> dict:
  """The SimulatorConfig fields the `--config.p3sim_<field>` flags set (SIMULATOR_FLAGS)."""
  out = {}
  for field, kind in SIMULATOR_FLAGS.items():
    value = config[f"p3sim_{field}"]
    if kind is str and value:
      out[field] = value
    elif kind is bool and value:
      if value not in ("true", "false"):
        raise ValueError(f"p3sim_{field} must be 'true' or 'false', got {value!r}")
      out[field] = value == "true"
    elif kind in (int, float) and value >= 0:
      out[field] = kind(value)
  return out


def p3sim_run_info(config, sim_config) -> dict:
  """What p3sim's predictions depend on, for run.json: a resumed --out with other settings is
  then an error (p3sim_jax.eval.runner compares run.json), not a silent mix of the old
  predictions and the new flags."""
  return dict(
    workdir=os.path.abspath(config.p3sim_workdir) if config.p3sim_workdir else "",
    config=config.p3sim_config,
    codecs={m: str(c) for m, c in sim_config.codecs.items()},
    simulator=json.loads(json.dumps(sim_config.simulator.to_dict(), default=str)),
  )


def seva_source_depth(config):
  """None (depth files) or the estimator path: monocular depth scaled to the poses per scene."""
  if config.depth_source == "dataset":
    return None
  if config.depth_source != "estimator":
    raise ValueError(f"depth_source must be 'dataset' or 'estimator', got {config.depth_source!r}")
  if not config.depth_estimator:
    raise ValueError("depth_source='estimator' needs --config.depth_estimator (e.g. depth_anything:/models/da3)")
  from data_pipeline.estimators.depth import make_depth_estimator
  from data_pipeline.estimators.flow import make_flow_estimator
  from data_pipeline.estimators.nvs_depth import EstimatedSourceDepth

  flow = make_flow_estimator(config.flow_estimator)
  if flow is None:
    raise ValueError("depth_source='estimator' needs a flow estimator to fix the scale (--config.flow_estimator=dis)")
  return EstimatedSourceDepth(make_depth_estimator(config.depth_estimator), flow, config.scale_neighbours)


def build_benchmark(config):
  from p3sim_jax.eval.editbench import EditBenchBenchmark
  from p3sim_jax.eval.seva import SevaBenchmark
  from p3sim_jax.eval.synthetic import SyntheticBenchmark

  if config.benchmark == "seva":
    return SevaBenchmark(config.data, views=config.views, size=config.seva_size, source_depth=seva_source_depth(config))
  if config.benchmark == "3deditbench":
    return EditBenchBenchmark(config.data, size=config.editbench_size)
  if config.benchmark == "synthetic":
    from data_pipeline.clip_format import load_clip

    if config.synthetic.generate_if_missing:
      ensure_synthetic_benchmark(config.data, config.synthetic)
    return SyntheticBenchmark(config.data, load_clip, target_frames=tuple(config.synthetic.target_frames))
  raise ValueError(f"unknown benchmark {config.benchmark!r}")


def main(argv) -> None:
  del argv
  logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
  config = _FLAGS["config"].value
  with config.unlocked():
    for field in ("benchmark", "data", "predictor", "predictions", "out", "views"):
      cli.set_if_given(config, field, getattr(flags.FLAGS, field))
  if not config.data:
    raise SystemExit("--data is required")
  if bool(config.predictor) == bool(config.predictions):
    raise SystemExit("give exactly one of --predictor NAME and --predictions DIR")
  if config.predictions and not os.path.isdir(config.predictions):
    raise SystemExit(f"--predictions {config.predictions!r} is not a directory (scoring it would score 0 items)")

  from p3sim_jax.eval.edit_adherence import make_mask_source
  from p3sim_jax.eval.lpips import LPIPS
  from p3sim_jax.eval.predictors import make_predictor
  from p3sim_jax.eval.runner import evaluate
  from p3sim_jax.eval.scoring import Scorer

  benchmark = build_benchmark(config)
  scorer = Scorer(LPIPS(config.lpips_weights or None), make_mask_source(config.mask_source))
  run_info = {"data": os.path.abspath(config.data), "mask_source": config.mask_source}
  if config.benchmark == "seva":
    run_info.update(views=config.views, size=config.seva_size, depth_source=config.depth_source)
    if config.depth_source == "estimator":
      run_info.update(depth_estimator=config.depth_estimator, flow_estimator=config.flow_estimator)
  elif config.benchmark == "3deditbench":
    run_info.update(size=config.editbench_size)
  else:
    run_info.update(target_frames=list(config.synthetic.target_frames))
  predictor = None
  if config.predictor == "p3sim":
    from data_pipeline.reference_codec import ReferenceCodec

    sim_config = cli.load_config_file(config.p3sim_config or cli.config_path("rollout"))
    with sim_config.unlocked():
      for modality, codec in config.p3sim_codecs.items():
        if codec:
          sim_config.codecs[modality] = codec
      if config.p3sim_sampling:
        from p3sim_jax.simulator.config import sampling_preset

        sim_config.simulator.update(sampling_preset(config.p3sim_sampling))
      sim_config.simulator.update(simulator_overrides(config))
    predictor = make_predictor(
      "p3sim", config=sim_config, workdir=config.p3sim_workdir or None, make_reference=ReferenceCodec
    )
    run_info["p3sim"] = p3sim_run_info(config, sim_config)
  elif config.predictor:
    predictor = make_predictor(config.predictor)
  agg = evaluate(
    benchmark,
    config.out,
    scorer,
    predictor=predictor,
    predictions_dir=config.predictions or None,
    run_info=run_info,
    limit=config.limit or None,
    grid_items=config.grid_items,
    batch_items=int(config.batch_items),
  )
  print(json.dumps(agg, sort_keys=True))


if __name__ == "__main__":
  _define_flags()
  cli.run(main)
