"""Where a decode step's time goes, and how much batching rows can buy: the sampler's
compiled decode loop (p3sim_jax.sampling.decode) timed per step at R rows, with the KV cache
at its real length and with a short one.

    python -m experiments.bench.decode_step [--configs small] [--rows 1,8] [--host_devices 2]

Per config and R: the loop runs --steps steps of two tokens each (a value, then the next
pointer, as a query plan does) from a cache of --context slots holding --fill tokens, with
random weights and cache contents (speed does not depend on them), under the paper's
sampling settings (--settings greedy: argmax, no top-k/top-p). `step_ms` is the median wall time per step over --repeats loops (after a
compiling one); `short_step_ms` is the same loop over a 128-slot cache (63 steps from an
empty one): the weights, the head and the sampling filters, with almost no attention. Their difference is the attention
over the cache, which grows with the rows: each row reads its own keys and values
(`cache_mib_per_row`, all layers, fp32 on CPU).

The batching figures, each from this run:
- decode_speedup_R = R * step_ms(1) / step_ms(R): what R rows per call gain in decoding;
- ceiling_R = R * step_ms(1) / short_step_ms(R): the gain if the cache attention cost nothing
  at R rows (an upper bound for any attention kernel or cache dtype: the rest of the step
  must still batch).
The rollout benchmark (experiments.bench.rollout) adds what does not batch (Gamma, the
memory) on top.

--host_devices N (CPU): run on N host devices (XLA's forced host platform device count),
the rows split over them as the sampler splits them over a mesh's data axis (a row count
that does not divide N is replicated), or with --split heads, the heads, MLP and vocabulary
over a tensor axis (every row on every device). The last stdout line is one JSON object.
"""

from __future__ import annotations

import json
import os
import time

from absl import flags

from experiments import cli, cpu_runtime

_CONFIGS = flags.DEFINE_list("configs", ["small"], "Model configs (experiments/configs/NAME.py).")
_ROWS = flags.DEFINE_list("rows", ["1", "8"], "Rows R per decode call.")
_CONTEXT = flags.DEFINE_integer("context", 1536, "Cache slots (the rollout bench's 128 px prompts: 1536).")
_FILL = flags.DEFINE_integer("fill", 800, "Tokens in the cache at the first step (their prefill: ~780).")
_STEPS = flags.DEFINE_integer("steps", 128, "Decode steps per timed loop.")
_REPEATS = flags.DEFINE_integer("repeats", 3, "Timed loops per measurement (median).")
_SETTINGS = flags.DEFINE_enum("settings", "paper", ["paper", "greedy"], "Sampling settings (greedy: no top-k/top-p).")
_HOST_DEVICES = flags.DEFINE_integer("host_devices", 0, "CPU host devices (0: as the process has).")
_SPLIT = flags.DEFINE_enum("split", "rows", ["rows", "heads"], "Over several devices: rows (data) or heads (tensor).")

SHORT_CONTEXT = 128


def _arrays(rows: int, steps: int, fill: int, value_lo: int, width: int):
  """Decode arrays of `rows` rows: each step writes the drawn value and one known token."""
  import numpy as np

  from p3sim_jax.sampling.plan import SAMPLE, DecodeArrays

  rng = np.random.default_rng(0)
  pointer = rng.integers(0, value_lo, (rows, steps)).astype(np.int32)
  return DecodeArrays(
    prefill_tokens=np.zeros((rows, 1), np.int32),  # unused: the loop starts from a filled cache
    prefill_positions=np.zeros((rows, 1, 4), np.int32),
    prefill_modality=np.zeros((rows, 1), np.int32),
    prefill_count=np.full(rows, fill, np.int32),
    step_tokens=np.stack([np.full((rows, steps), SAMPLE, np.int32), pointer], -1),
    step_positions=rng.integers(0, 8, (rows, steps, 2, 4)).astype(np.int32),
    step_modality=np.ones((rows, steps, 2), np.int32),
    step_count=np.full((rows, steps), 2, np.int32),
    value_lo=np.full((rows, steps), value_lo, np.int32),
    value_hi=np.full((rows, steps), value_lo + width, np.int32),
    num_values=np.full(rows, steps, np.int32),
  )


def time_decode(sampler, rows: int, context: int, fill: int, steps: int, repeats: int) -> dict:
  """Median wall and CPU milliseconds per decode step of `sampler`'s model at `rows` rows."""
  import functools

  import jax
  import jax.numpy as jnp
  import numpy as np
  from flax import nnx

  from p3sim_jax.sampling import GREEDY, PAPER, filters
  from p3sim_jax.sampling import decode as decode_lib
  from p3sim_jax.sampling.sampler import rows_context

  cfg = sampler.cfg
  width = min(1000, cfg.vocab_size // 2)
  a = _arrays(rows, steps, min(fill, context - 2 * steps), cfg.vocab_size - width, width)
  settings = filters.settings_arrays(GREEDY if _SETTINGS.value == "greedy" else PAPER, rows)
  k_cap = filters.candidate_cap(settings, width)
  keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(rows))
  ctx = functools.partial(rows_context, sampler.mesh, sampler.rules, rows)  # as the sampler runs `rows` rows

  def fresh_state(params):
    model = nnx.merge(sampler.graphdef, params)
    with ctx():
      cache = jax.tree.map(
        lambda c: jax.random.normal(jax.random.key(1), c.shape, c.dtype), model.init_cache(rows, context)
      )
      cache = cache.constrain()
      return decode_lib.DecodeState(cache, jnp.asarray(a.prefill_count), jnp.zeros((rows, cfg.d_model), cfg.dtype))

  def run(params, state, arrays, keys, settings):
    model = nnx.merge(sampler.graphdef, params)
    with ctx():
      return decode_lib.decode(
        model, state, arrays, keys, settings, k_cap=k_cap, value_width=width, return_logits=False
      )

  init = jax.jit(fresh_state)
  loop = jax.jit(run, donate_argnums=(1,))
  out, _ = loop(sampler.params, init(sampler.params), a, keys, settings)  # compiles
  jax.block_until_ready(out)
  wall, cpu = [], []
  for _ in range(repeats):
    state = jax.block_until_ready(init(sampler.params))
    t0, c0 = time.perf_counter(), time.process_time()
    out, _ = loop(sampler.params, state, a, keys, settings)
    jax.block_until_ready(out)
    wall.append(time.perf_counter() - t0)
    cpu.append(time.process_time() - c0)
  return dict(ms=1e3 * float(np.median(wall)) / steps, cpu_ms=1e3 * float(np.median(cpu)) / steps)


def build_sampler(name: str):
  import jax

  from p3sim_jax.sampling import Sampler
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator.build import device_mesh, random_psi

  config = cli.load_config_file(cli.config_path(name))
  model = random_psi(config.model, Vocabulary.from_config(config.sequence))
  n = len(jax.local_devices())
  shape = dict(data=n, fsdp=1, tensor=1) if _SPLIT.value == "rows" else dict(data=1, fsdp=1, tensor=n)
  mesh = device_mesh(shape) if n > 1 else None
  return Sampler.from_model(model, mesh=mesh, progress_every=0), model.cfg


def bench_config(name: str, rows_list, context: int, fill: int, steps: int, repeats: int) -> dict:
  import numpy as np

  from p3sim_jax.kernels.cached_attention import cache_dtype

  sampler, cfg = build_sampler(name)
  itemsize = np.dtype(cache_dtype(cfg.dtype)).itemsize
  cache_bytes = 2 * cfg.num_layers * cfg.kv_heads * context * cfg.head_dim * itemsize  # one row, k and v
  out = {"parameters": cfg.param_count(), "cache_mib_per_row": cache_bytes / 2**20, "by_rows": {}}
  for r in rows_list:
    full = time_decode(sampler, r, context, fill, steps, repeats)
    short = time_decode(sampler, r, SHORT_CONTEXT, 0, SHORT_CONTEXT // 2 - 1, repeats)
    attention_ms = max(full["ms"] - short["ms"], 0.0)
    row = dict(
      step_ms=full["ms"],
      step_cpu_ms=full["cpu_ms"],
      short_step_ms=short["ms"],
      attention_ms_per_row=attention_ms / r,
      # None where the cache attention is below the timing noise (a tiny model's short cache)
      attention_gib_per_s=(r * cache_bytes / 2**30) / (attention_ms / 1e3) if attention_ms > 0 else None,
    )
    rate = "n/a" if row["attention_gib_per_s"] is None else f"{row['attention_gib_per_s']:.1f} GiB/s"
    out["by_rows"][str(r)] = row
    print(
      f"{name} R={r}: step {row['step_ms']:.1f} ms ({row['step_cpu_ms']:.1f} CPU ms), "
      f"short cache {row['short_step_ms']:.1f} ms; cache attention {row['attention_ms_per_row']:.2f} ms "
      f"per row ({out['cache_mib_per_row']:.0f} MiB per row at {rate})",
      flush=True,
    )
  one = out["by_rows"].get("1")
  if one:
    for r, row in out["by_rows"].items():
      if r != "1":
        out[f"decode_speedup_{r}"] = round(int(r) * one["step_ms"] / row["step_ms"], 2)
        out[f"ceiling_{r}"] = round(int(r) * one["step_ms"] / row["short_step_ms"], 2)
  return out


def main(argv) -> None:
  del argv
  cpu_runtime.force_host_devices(_HOST_DEVICES.value)  # before the backend starts
  import jax

  rows = [int(r) for r in _ROWS.value]
  if min(rows) < 1 or _STEPS.value < 1 or _CONTEXT.value < 2 * _STEPS.value:
    raise ValueError(f"need rows >= 1, steps >= 1 and --context >= 2 * steps = {2 * _STEPS.value}")
  load0 = os.getloadavg()[0]
  result = {
    "backend": jax.default_backend(),
    "devices": len(jax.local_devices()),
    "cpu_count": os.cpu_count(),
    "context": _CONTEXT.value,
    "fill": _FILL.value,
    "steps": _STEPS.value,
    "settings": _SETTINGS.value,
    "split": _SPLIT.value,
    "load_avg_1min_start": round(load0, 2),
    "per_config": {},
  }
  for name in _CONFIGS.value:
    result["per_config"][name] = bench_config(name, rows, _CONTEXT.value, _FILL.value, _STEPS.value, _REPEATS.value)
    summary = {k: v for k, v in result["per_config"][name].items() if k.startswith(("decode_speedup", "ceiling"))}
    print(f"{name}: {summary}", flush=True)
  result["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
  print(json.dumps(result, sort_keys=True))


if __name__ == "__main__":
  cli.run(main)
