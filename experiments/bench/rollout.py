"""Rollout throughput: items/s and frames/s with B = 1, 4, 8 items per batched simulator step.

    python -m experiments.bench.rollout [--configs tiny,small] [--items 8] [--steps 1]

An item is one rollout of --steps steps (Rollout, scene-memory conditioning) from frame 0 of
a held-out synthetic clip at 128 px (cases nvs, object, joint in turn, so evidence counts
differ from item to item). B items step together: each step is one `Simulator.step_many`
call (one sampler call for the B prompts, each codec once per modality; a short last batch
is padded to B prompts). Models: the configs' `model` blocks (experiments/configs/tiny.py,
small.py) with random weights (speed does not depend on them) and their 128 px sequence
layout; codecs: the training-free reference codecs (data_pipeline.reference_codec), as the
quickstart's token store used; sampling: the paper's settings (temperature 1, top-k 1000,
top-p 0.9), S = --samples futures per step.

Per config and B: one untimed pass over the items (it compiles every shape the items need),
then one timed pass over the same items; `compiles_after_warmup` counts XLA compilations in
the timed pass (CompileCounter; 0 = the shape buckets held). The breakdown sums each part over
the timed pass: Gamma (the memory's geometrize; --conditioning=frame: geometrize from the
latest frame), memory (integrating each prediction and frame 0), encode, prefill, decode (the sampler's loop), decode of codes (the codecs and the
code grids), labels, sampler host work (plans, sequences), the rest (checks, prompts).
items_per_s = items / wall time of the timed pass; frames_per_s = predicted frames
(items x steps x samples) / that time; items_per_cpu_s = items / this process's CPU time in
that pass (on a CPU shared with other processes the wall-time figures move with their load;
CPU time much less).

The last stdout line is one JSON object: per config and B the figures and the breakdown, and
items_per_s_b1, items_per_s_b8 and batch_speedup_8 = items_per_s_b8 / items_per_s_b1 of the
small config (of the last config given when small is not among them), all from this run,
and batch_speedup_8_cpu_time, the same ratio in items per CPU second.
The CPU may be shared with other processes: the 1-minute load average is recorded at the start
and the end.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import time

import jax
from absl import flags

from experiments import cli, cpu_runtime

_CONFIGS = flags.DEFINE_list("configs", ["tiny", "small"], "Model configs (experiments/configs/NAME.py).")
_ITEMS = flags.DEFINE_integer("items", 8, "Items (rollouts) per pass.")
_STEPS = flags.DEFINE_integer("steps", 1, "Steps per item (step 2 on uses the anchored 3-slot layout).")
_SAMPLES = flags.DEFINE_integer("samples", 1, "Samples (futures) per step.")
_BATCHES = flags.DEFINE_list("batches", ["1", "4", "8"], "Items per call B.")
_CONDITIONING = flags.DEFINE_enum(
  "conditioning", "memory", ["memory", "frame"], "Gamma from the scene memory (rollouts) or from the latest frame."
)
_COMPUTE_DTYPE = flags.DEFINE_string("compute_dtype", "", "Sampler compute dtype ('' = the model config's).")
_HOST_DEVICES = flags.DEFINE_integer("host_devices", 0, "CPU host devices to split rows over (0: as the process has).")

log = logging.getLogger("bench.rollout")
PARTS = ("gamma", "memory", "encode", "prefill", "decode", "decode_codes", "labels", "sampler_host", "other")


def build_simulator(name: str):
  from data_pipeline.reference_codec import ReferenceCodec
  from experiments.configs import rollout as rollout_config
  from p3sim_jax import parallel as sharding_lib
  from p3sim_jax.model import PsiConfig, init_psi
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator import Simulator, SimulatorConfig

  config = cli.load_config_file(cli.config_path(name))
  if int(config.sequence.image_size) != 128:
    raise ValueError(
      f"config {name}: the rollout bench runs at 128 px, the config's sequence is {config.sequence.image_size}"
    )
  vocab = Vocabulary.from_config(config.sequence)
  cfg = PsiConfig.from_config(
    dict(config.model.to_dict(), vocab_size=vocab.vocab_size, num_token_types=vocab.num_token_types)
  )
  log.info("%s: d_model %d, %d layers, %.1fM parameters", name, cfg.d_model, cfg.num_layers, cfg.param_count() / 1e6)
  codecs = {m: ReferenceCodec(m, s.n_codes, s.codebook_size, vocab.patch_size) for m, s in vocab.specs.items()}
  sim_cfg = SimulatorConfig.from_config(dict(rollout_config.simulator_config(), conditioning=_CONDITIONING.value))
  kw = dict(length_bucket=128, step_bucket=128)
  if _COMPUTE_DTYPE.value:
    kw["compute_dtype"] = _COMPUTE_DTYPE.value
  devices = jax.local_devices()
  if len(devices) > 1:  # rows over every device, Psi replicated
    kw["mesh"] = sharding_lib.make_mesh(rollout_config.sampler_mesh(), devices)
  return Simulator.from_model(init_psi(cfg, seed=0), vocab, codecs, sim_cfg, **kw), cfg.param_count()


def make_clips(n: int, frames: int, size: int = 128) -> list:
  from data_pipeline.synthetic import SyntheticConfig, generate_clip
  from p3sim_jax.eval.synthetic import CASE_OVERRIDES, CASES, heldout_seed

  cases = [CASES[i % len(CASES)] for i in range(n)]
  return [
    generate_clip(heldout_seed(c, i), SyntheticConfig(size=size, frames=frames, **CASE_OVERRIDES[c]))
    for i, c in enumerate(cases)
  ]


def run_pass(sim, clips, batch: int, steps: int, samples: int) -> tuple[float, dict]:
  """Roll every clip out `steps` steps, `batch` clips per batched step -> (wall seconds, parts)."""
  from p3sim_jax.simulator import check_frame

  parts = collections.defaultdict(float)
  t_start = time.perf_counter()
  for g in range(0, len(clips), batch):
    group = clips[g : g + batch]
    runs = []
    for c in group:
      first = check_frame(c.rgb[0], c.depth[0], c.K, c.poses[0], c.seg[0], size=sim.image_size)
      t0 = time.perf_counter()
      runs.append(sim.start(first))  # integrates frame 0
      parts["memory"] += time.perf_counter() - t0
    for step in range(steps):
      t_step = time.perf_counter()
      items = []
      for k, (run, c) in enumerate(zip(runs, group)):
        motions = None if c.object_poses is None else c.motions(step, step + 1)
        t0 = time.perf_counter()
        items.append(run.next_item(c.poses[step + 1], motions, key=jax.random.key(1000 * (g + k) + step)))
        parts["gamma"] += time.perf_counter() - t0
      t_many = time.perf_counter()
      outs = sim.step_many(items, num_samples=samples, pad_to=batch)
      many = time.perf_counter() - t_many
      t0 = time.perf_counter()
      for run, item, out in zip(runs, items, outs):
        run.accept(item, out)
      parts["memory"] += time.perf_counter() - t0
      t, res = outs[0].timings, outs[0].samples
      parts["gamma"] += sum(o.timings["geometry"] for o in outs)  # 0 with the memory's conditioning
      parts["encode"] += t["encode"]
      parts["prefill"] += res.prefill_s
      parts["decode"] += res.decode_s
      parts["sampler_host"] += t["sample"] - res.prefill_s - res.decode_s
      parts["decode_codes"] += t["decode"]
      parts["labels"] += sum(o.timings["labels"] for o in outs)
      accounted = sum(o.timings["geometry"] + o.timings["labels"] for o in outs) + t["encode"] + t["sample"]
      parts["other"] += many - accounted - t["decode"]
      log.info("batch %d, step %d: %d items in %.2fs", g // batch, step + 1, len(group), time.perf_counter() - t_step)
  return time.perf_counter() - t_start, dict(parts)


def bench_config(name: str, clips, batches, steps: int, samples: int) -> dict:
  from p3sim_jax.simulator.compiles import CompileCounter

  sim, params = build_simulator(name)
  out = {"parameters": params, "by_batch": {}}
  for b in batches:
    with CompileCounter() as warm:
      warm_s, _ = run_pass(sim, clips, b, steps, samples)
    with CompileCounter() as timed:
      c0 = time.process_time()
      wall, parts = run_pass(sim, clips, b, steps, samples)
      cpu = time.process_time() - c0
    n = len(clips)
    row = dict(
      items_per_s=n / wall,
      frames_per_s=n * steps * samples / wall,
      seconds=wall,
      cpu_seconds=cpu,  # this process's CPU time (all threads): less sensitive to other processes' load
      items_per_cpu_s=n / cpu,
      warmup_seconds=warm_s,
      warmup_compiles=warm.count,
      compiles_after_warmup=timed.count,
      breakdown_s={k: round(parts.get(k, 0.0), 3) for k in PARTS},
    )
    out["by_batch"][b] = row
    print(
      f"{name} B={b}: {row['items_per_s']:.3f} items/s, {row['frames_per_s']:.3f} frames/s "
      f"({n} items x {steps} step(s) x {samples} sample(s) in {wall:.1f}s, {cpu:.1f} CPU s; warm-up {warm_s:.1f}s, "
      f"{warm.count} compilations; {timed.count} after it)"
    )
    print("  breakdown (s): " + ", ".join(f"{k} {row['breakdown_s'][k]:.2f}" for k in PARTS), flush=True)
  return out


def main(argv):
  del argv
  cpu_runtime.force_host_devices(_HOST_DEVICES.value)  # before the backend starts
  logging.getLogger().setLevel(logging.INFO)
  batches = [int(b) for b in _BATCHES.value]
  steps, samples = _STEPS.value, _SAMPLES.value
  if min(batches + [steps, samples, _ITEMS.value]) < 1:
    raise SystemExit("--items, --steps, --samples and --batches must be >= 1")
  result = {
    "device": jax.devices()[0].device_kind,
    "backend": jax.default_backend(),
    "cpu_count": os.cpu_count(),
    "load_avg_1min_start": round(os.getloadavg()[0], 1),
    "items": _ITEMS.value,
    "steps": steps,
    "samples": samples,
    "image_size": 128,
    "codecs": "reference",
    "conditioning": _CONDITIONING.value,
    "devices": len(jax.local_devices()),
  }
  clips = make_clips(_ITEMS.value, steps + 1)
  per_config = {name: bench_config(name, clips, batches, steps, samples) for name in _CONFIGS.value}
  result["per_config"] = per_config
  main_config = "small" if "small" in per_config else _CONFIGS.value[-1]
  rows = per_config[main_config]["by_batch"]
  result["speedup_config"] = main_config
  if 1 in rows:
    result["items_per_s_b1"] = round(rows[1]["items_per_s"], 4)
  if 8 in rows:
    result["items_per_s_b8"] = round(rows[8]["items_per_s"], 4)
  if 1 in rows and 8 in rows:
    result["batch_speedup_8"] = round(rows[8]["items_per_s"] / rows[1]["items_per_s"], 2)
    result["batch_speedup_8_cpu_time"] = round(rows[8]["items_per_cpu_s"] / rows[1]["items_per_cpu_s"], 2)
  result["compiles_after_warmup"] = sum(
    r["compiles_after_warmup"] for c in per_config.values() for r in c["by_batch"].values()
  )
  result["load_avg_1min_end"] = round(os.getloadavg()[0], 1)  # other processes may share this CPU
  print(json.dumps(result, sort_keys=True))


if __name__ == "__main__":
  cli.run(main)
