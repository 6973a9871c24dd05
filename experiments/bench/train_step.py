"""Train-step speed on this machine, against its own bf16->fp32 matmul peak.

    python -m experiments.bench.train_step [--config experiments/configs/small.py] [--profile]

Runs on one CPU device (all cores; no simulated devices). Measures, in the same process:
  peak      median FLOP/s of a large bf16 x bf16 -> fp32 matmul (the best of a few shapes);
            every timed step is also bracketed by peak samples (mfu_vs_bracketing_peak_median),
  step      median wall time of the jitted train step (after warm-up) for the config and
            for tiny.py, with model FLOPs from p3sim_jax.train.flops (causal; PaLM's beside it),
and with --profile a breakdown of the step's device time by HLO op category from a
jax.profiler trace. The last line printed is one JSON object; `mfu_vs_matmul_peak` is the
config's model FLOP/s over the peak.
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import math
import os
import re
import statistics
import tempfile
import time

# A CPU benchmark: never let an installed libtpu initialise (its profiler plugin crashes the
# CPU profile, and it takes a lockfile in the temp directory).
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from absl import flags  # noqa: E402

from experiments import cli  # noqa: E402

CONFIG = cli.define_config("small")
REPEATS = flags.DEFINE_integer("repeats", 5, "Timed train steps per config (median reported).")
PROFILE = flags.DEFINE_bool("profile", True, "Trace one step and break its time down by op.")
TINY = flags.DEFINE_bool("tiny", True, "Also time experiments/configs/tiny.py.")


@functools.cache
def _matmul(shape):
  m, k, n = shape
  a, b = jnp.ones((m, k), jnp.bfloat16), jnp.ones((k, n), jnp.bfloat16)
  f = jax.jit(lambda a, b: jnp.dot(a, b, preferred_element_type=jnp.float32))
  f(a, b).block_until_ready()
  return f, a, b


def peak_once(shape, iters: int = 3) -> float:
  """FLOP/s of `iters` back-to-back matmuls of `shape` (one sample)."""
  f, a, b = _matmul(tuple(shape))
  t = time.perf_counter()
  for _ in range(iters):
    out = f(a, b)
  out.block_until_ready()
  return 2.0 * iters * math.prod(shape) / (time.perf_counter() - t)


def matmul_peak(repeats: int = 5) -> dict:
  """Best median FLOP/s over a few square/rectangular bf16 matmuls with fp32 accumulation."""
  best = {"flops_per_s": 0.0}
  for shape in ((2048, 2048, 2048), (4096, 2048, 2048), (2048, 4096, 1024)):
    fl = statistics.median([peak_once(shape, 1) for _ in range(repeats)])
    if fl > best["flops_per_s"]:
      best = {"flops_per_s": fl, "shape": list(shape)}
  return best


def _setup(config):
  from p3sim_jax import parallel
  from p3sim_jax.train.state import build
  from p3sim_jax.train.step import jit_train_step
  from p3sim_jax.train.synthetic_tokens import SyntheticTokenSource

  with config.unlocked():
    config.mesh.update(dict(data=1, fsdp=1, tensor=1))
  mesh = parallel.make_mesh(config.mesh, jax.devices()[:1])
  setup = build(config, mesh)
  state = setup.init_state(0)
  src = SyntheticTokenSource(
    seed=0,
    global_batch=config.data.global_batch,
    grid=8,
    frames=4,
    codebook=64,
    sharding=parallel.batch_sharding(mesh),
  )
  if src.vocab_size > setup.model_cfg.vocab_size:
    raise ValueError("bench source vocabulary exceeds the model's")
  batch = src.next_batch(int(config.sequence.length))
  step = jit_train_step(setup, config.train, config.schedule)
  return setup, state, batch, step


def time_step(config, repeats: int, peak_shape) -> dict:
  """Median step time; each timed step is bracketed by matmul-peak samples, so the ratio
  is taken against the peak the machine gave at that moment (this host is shared)."""
  from p3sim_jax.train import flops as flops_lib

  setup, state, batch, step = _setup(config)
  t = time.perf_counter()
  state, m = step(state, batch)
  jax.block_until_ready(m)
  first = time.perf_counter() - t
  times, peaks = [], []
  for _ in range(repeats):
    before = peak_once(peak_shape)
    t = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t)
    peaks.append(0.5 * (before + peak_once(peak_shape)))
  cfg = setup.model_cfg
  gb, length = int(config.data.global_batch), int(config.sequence.length)
  fl = flops_lib.flops_per_step(cfg, gb, length)
  fl_palm = flops_lib.flops_per_step(cfg, gb, length, causal=False)
  med = statistics.median(times)
  return {
    "params": cfg.param_count(),
    "global_batch": gb,
    "seq_len": length,
    "tokens_per_step": gb * length,
    "model_flops_per_step": fl,
    "model_flops_per_step_palm": fl_palm,
    "model_flops_per_s_palm": fl_palm / med,
    "step_s_median": med,
    "step_s_all": [round(x, 4) for x in times],
    "first_step_s": first,
    "model_flops_per_s": fl / med,
    "tokens_per_s": gb * length / med,
    "remat": cfg.remat,
    "attention": cfg.attention,
    "loss": float(m["loss"]),
    "bracketing_peak_flops_per_s": [round(p / 1e9, 1) * 1e9 for p in peaks],
    "mfu_vs_bracketing_peak_median": statistics.median(fl / t / p for t, p in zip(times, peaks)),
    "_state": state,
    "_step": step,
    "_batch": batch,
  }


def hlo_categories(hlo_text: str) -> dict[str, str]:
  """Instruction name -> category, from the compiled HLO: a fusion is classified by the ops
  in the computation it calls (a dot with batch dims is attention's QK^T / PV)."""
  bodies: dict[str, str] = {}
  for m in re.finditer(r"^%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", hlo_text, re.S | re.M):
    bodies[m.group(1)] = m.group(2)

  def classify(text: str) -> str:
    if " dot(" in text:
      if " exponential(" in text:  # YNNPACK fuses attention's max/exp/sum into its dots
        return "matmul + softmax: attention (fused)"
      return "matmul: attention (batched)" if "lhs_batch_dims" in text else "matmul: dense"
    if " custom-call(" in text and "matmul" in text.lower():
      return "matmul: dense"
    if " exponential(" in text or " log(" in text:
      return "softmax / logsumexp (exp)"
    if " reduce(" in text:
      return "reductions"
    if " gather(" in text or " scatter(" in text or "dynamic-update-slice(" in text:
      return "gather / scatter"
    if " transpose(" in text or " copy(" in text:
      return "copies / transposes"
    return "elementwise"

  out = {}
  for line in hlo_text.splitlines():
    m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (.*)", line)
    if not m:
      continue
    name, rest = m.groups()
    called = re.search(r"calls=%?([\w.\-]+)", rest)
    out[name] = classify(bodies.get(called.group(1), "") if called else " " + rest)
  return out


def profile_step(run: dict) -> dict:
  """Trace one step; sum each XLA op's event time and group by HLO category."""
  step, state, batch = run["_step"], run["_state"], run["_batch"]
  cats_of = hlo_categories(step.lower(state, batch).compile().as_text())
  with tempfile.TemporaryDirectory() as d:
    jax.profiler.start_trace(d)
    state, m = step(state, batch)
    jax.block_until_ready(m)
    jax.profiler.stop_trace()
    paths = [os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs if f.endswith(".xplane.pb")]
    if not paths:
      return {"error": "no trace written"}
    data = jax.profiler.ProfileData.from_file(paths[0])
  by_op: dict[str, float] = collections.Counter()
  for plane in data.planes:
    for line in plane.lines:
      for ev in line.events:
        if ev.name in cats_of:  # XLA ops only (not executor / python spans)
          by_op[ev.name] += ev.duration_ns / 1e9
  total = sum(by_op.values()) or 1.0
  cats: dict[str, float] = collections.Counter()
  for name, sec in by_op.items():
    cats[cats_of[name]] += sec
  top = sorted(by_op.items(), key=lambda kv: -kv[1])[:10]
  return {
    "op_seconds_summed_over_threads": round(total, 3),
    "by_category": {k: round(v / total, 3) for k, v in sorted(cats.items(), key=lambda kv: -kv[1])},
    "top_ops": [[n, cats_of[n], round(sec, 3)] for n, sec in top],
  }


def main(argv):
  del argv
  logging.getLogger().setLevel(logging.INFO)
  config = CONFIG.value
  logging.info("devices: %s", jax.devices())
  peak = matmul_peak()
  logging.info("bf16->fp32 matmul peak: %.1f GFLOP/s %s", peak["flops_per_s"] / 1e9, peak["shape"])
  run = time_step(config, REPEATS.value, peak["shape"])
  logging.info(
    "step %.3fs (median of %d), %.1f GFLOP/s", run["step_s_median"], REPEATS.value, run["model_flops_per_s"] / 1e9
  )
  out = {
    "config": "small",
    "peak_matmul_flops_per_s": peak["flops_per_s"],
    "peak_matmul_shape": peak["shape"],
    **{k: v for k, v in run.items() if not k.startswith("_")},
  }
  out["mfu_vs_matmul_peak"] = run["model_flops_per_s"] / peak["flops_per_s"]
  out["mfu_vs_matmul_peak_palm_formula"] = run["model_flops_per_s_palm"] / peak["flops_per_s"]
  if PROFILE.value:
    out["profile"] = profile_step(run)
    logging.info("profile: %s", json.dumps(out["profile"]))
  if TINY.value:
    from experiments.configs import tiny

    t = time_step(tiny.get_config(), REPEATS.value, peak["shape"])
    out["tiny"] = {k: v for k, v in t.items() if not k.startswith("_")}
    out["tiny"]["mfu_vs_matmul_peak"] = t["model_flops_per_s"] / peak["flops_per_s"]
  peak2 = matmul_peak()  # the machine is shared: bracket the run
  out["peak_matmul_flops_per_s_after"] = peak2["flops_per_s"]
  print(json.dumps(out))


if __name__ == "__main__":
  cli.run(main)
