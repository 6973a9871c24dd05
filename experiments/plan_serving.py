"""Ahead-of-time serving plan: where the 7B samples, compiled for TPU slices on this (CPU) host.

    make plan-env                     # libtpu, the TPU compiler, in its own .venv-plan
    .venv-plan/bin/python -m experiments.plan_serving --config experiments/configs/p3sim_7b_v5e256.py

experiments.plan compiles the training step; this compiles the sampler's two programs the
same way (abstract TPU devices from jax.experimental.topologies, abstract inputs with
shardings, libtpu's compiler; nothing runs): the prefill of one prompt's evidence, repeated
for S futures (p3sim_jax.sampling.decode.prefill + repeat_rows), and one cached decode step
for those S rows (decode.decode over one value). Per slice (--slices, default v5e-8 and
v5e-16), futures S (--samples) and context length (--lengths) it reports per chip:

  weights_bytes, kv_cache_bytes    the chip's share of the parameters (as the sampler stores
                                   them: block and head matrices in the compute dtype) and of
                                   the S-row KV cache at the context length
  prefill / decode                 the compiled programs' memory analysis (arguments, outputs,
                                   temporaries, code; total)
  peak_bytes, fits_hbm             weights + cache + the larger program's temporaries and code
                                   (all resident while serving), against plan.hbm_bytes
  decode_read_bytes                what one decode step reads from HBM: every weight the chip
                                   multiplies with (its tensor shard; FSDP-split weights are
                                   gathered whole) and its whole cache (attention reads every
                                   slot, masked)
  decode_step_lower_bound_s        decode_read_bytes / --hbm_bandwidth (819 GB/s on v5e)
  compiler_decode_step_s           the same from the compiled decode program's own "bytes
                                   accessed" (cost analysis; it counts the cache's copies too)

The evidence is the context minus --query_tokens (default one 256 px RGB frame: 256 patches
x (1 pointer + 4 values)), prefilled in chunks of at most --prefill_chunk as the sampler does.
--layout tensor (default) splits heads, MLP and vocabulary over all chips of the slice, the
usual serving layout; --layout fsdp keeps the training config's mesh. The last line printed
is one JSON object with every case, after a markdown table of them (docs/results.md §5).
"""

from __future__ import annotations

import json
import logging
import math
import time

import numpy as np
from absl import flags

from experiments import cli

HBM_BANDWIDTH = 819e9  # bytes/s per v5e chip
_FLAGS: dict = {}


def _define_flags():
  _FLAGS["config"] = cli.define_config("p3sim_7b_v5e256")
  flags.DEFINE_list("slices", ["v5e:2x4", "v5e:4x4"], "TPU topologies (v5e-8, v5e-16).")
  flags.DEFINE_list("samples", ["1", "8"], "Futures S sampled from one prompt.")
  flags.DEFINE_list("lengths", ["4096", "8192"], "Context lengths (KV cache slots).")
  flags.DEFINE_enum("layout", "tensor", ["tensor", "fsdp"], "tensor: model parallel; fsdp: the config's mesh.")
  flags.DEFINE_integer("query_tokens", 1280, "Tokens the sampler writes after the prefill (one RGB frame).")
  flags.DEFINE_integer("prefill_chunk", 4096, "Longest prefill chunk (the Sampler's prefill_chunk).")
  flags.DEFINE_integer("length_bucket", 128, "Prefill and cache lengths round up to this (the Sampler's).")
  flags.DEFINE_float("hbm_bandwidth", HBM_BANDWIDTH, "HBM bytes/s per chip for the decode lower bound.")


def prefill_chunking(n: int, prefill_chunk: int, bucket: int) -> tuple[int, int]:
  """(padded prefill length, chunk) for n evidence tokens, as Sampler.sample cuts them: as many
  chunks as prefill_chunk needs, as equal as the bucket allows."""
  from p3sim_jax.sampling.plan import round_up

  n = round_up(n, bucket)
  pieces = -(-n // prefill_chunk)
  if pieces == 1:
    return n, n
  chunk = round_up(-(-n // pieces), bucket)
  return pieces * chunk, chunk


def serving_mesh(devices, layout: str, mesh_cfg=None):
  """tensor: every chip on the tensor axis; fsdp: the config's (data, fsdp, tensor) mesh."""
  from p3sim_jax import parallel

  if layout == "tensor":
    mesh_cfg = dict(data=1, fsdp=1, tensor=-1)
  elif layout != "fsdp":
    raise ValueError(f"layout must be 'tensor' or 'fsdp', got {layout!r}")
  return parallel.make_mesh(mesh_cfg, devices)


def _nbytes(x) -> int:
  return int(math.prod(x.shape)) * np.dtype(x.dtype).itemsize


def _shard_bytes(x, sharding) -> int:
  return int(math.prod(sharding.shard_shape(x.shape))) * np.dtype(x.dtype).itemsize


def _tensor_split(sharding, mesh) -> int:
  """How many ways a parameter's compute is split: its shards over the "tensor" axis (shards
  over "data"/"fsdp" are gathered before a matmul, so every chip reads the whole of those)."""
  spec = sharding.spec
  n = 1
  for entry in spec:
    for axis in entry if isinstance(entry, tuple) else (entry,):
      if axis == "tensor":
        n *= mesh.shape["tensor"]
  return n


def _bytes_accessed(compiled) -> float | None:
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  return float(cost["bytes accessed"]) if cost and "bytes accessed" in cost else None


def plan_case(
  model_cfg,
  graphdef,
  mesh,
  *,
  num_samples: int,
  context: int,
  query_tokens: int,
  value_width: int,
  prefill_chunk: int = 4096,
  length_bucket: int = 128,
  hbm_bytes: int,
  hbm_bandwidth: float = HBM_BANDWIDTH,
  rules=None,
) -> dict:
  """Compile prefill (1 prompt -> num_samples rows) and one decode step; report per-chip bytes.
  value_width: the widest range a value is drawn from (the largest codebook).

  Uses p3sim_jax.sampling.decode's prefill, repeat_rows and decode, jitted as the Sampler jits
  them (parameters as arguments, the graph static, the logical-axis rules of the mesh), with
  the Sampler's parameter dtypes (sampler.cast_matrices: matrices in the compute dtype).
  Traced under the mesh's logical-axis rules, so every backend choice (cache dtype, attention
  operands; p3sim_jax.kernels.backend.platform) is the mesh's platform, not this host's.
  """
  import jax
  import jax.numpy as jnp
  from flax import nnx
  from jax.sharding import NamedSharding
  from jax.sharding import PartitionSpec as P

  from p3sim_jax import parallel
  from p3sim_jax.model import Psi
  from p3sim_jax.sampling import decode as decode_lib
  from p3sim_jax.sampling import filters
  from p3sim_jax.sampling import sampler as sampler_lib
  from p3sim_jax.sampling.plan import DecodeArrays

  rules = tuple(parallel.RULES if rules is None else rules)
  num_samples, context, query_tokens = int(num_samples), int(context), int(query_tokens)
  if num_samples < 1 or not 0 < query_tokens < context:
    raise ValueError(
      f"need num_samples >= 1 and 0 < query_tokens < context, got {num_samples}, {query_tokens}, {context}"
    )
  cache_len = -(-context // length_bucket) * length_bucket
  n, chunk = prefill_chunking(context - query_tokens, prefill_chunk, length_bucket)
  rows = num_samples

  # Parameters as the Sampler holds them on an accelerator, sharded like training.
  abstract = nnx.state(nnx.eval_shape(lambda: Psi(model_cfg, rngs=nnx.Rngs(0))), nnx.Param)
  specs = parallel.param_specs(abstract, mesh, rules)
  shardings = parallel.to_shardings(specs, mesh)
  pure = nnx.to_pure_dict(abstract)
  cast = jax.eval_shape(lambda p: sampler_lib.cast_matrices(p, model_cfg.dtype), pure)
  shardings = nnx.to_pure_dict(shardings) if not isinstance(shardings, dict) else shardings
  params = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), cast, shardings)

  replicated = NamedSharding(mesh, P())

  def spec(shape, dtype=jnp.int32):
    return jax.ShapeDtypeStruct(shape, dtype, sharding=replicated)

  m, w = 1, 2  # one decode step: the drawn value and the next patch's pointer
  arrays = DecodeArrays(
    prefill_tokens=spec((1, n)),
    prefill_positions=spec((1, n, 4)),
    prefill_modality=spec((1, n)),
    prefill_count=spec((1,)),
    step_tokens=spec((rows, m, w)),
    step_positions=spec((rows, m, w, 4)),
    step_modality=spec((rows, m, w)),
    step_count=spec((rows, m)),
    value_lo=spec((rows, m)),
    value_hi=spec((rows, m)),
    num_values=spec((rows,)),
  )
  prefill_arrays = arrays._replace(**{f: spec((1,) + getattr(arrays, f).shape[1:]) for f in arrays._fields[4:]})

  def prefill(params, a):
    model = nnx.merge(graphdef, params)
    with sampler_lib.rows_context(mesh, rules, 1):
      state = decode_lib.prefill(model, a, cache_len=cache_len, chunk=chunk)
    with sampler_lib.rows_context(mesh, rules, rows):
      return decode_lib.repeat_rows(state, num_samples)

  settings = filters.settings_arrays(filters.PAPER, rows)
  settings_abstract = jax.tree.map(lambda x: spec(np.shape(x), np.asarray(x).dtype), settings)
  width = int(value_width)
  k_cap = filters.candidate_cap(settings, width)

  def decode(params, state, a, keys, st):
    model = nnx.merge(graphdef, params)
    with sampler_lib.rows_context(mesh, rules, rows):
      return decode_lib.decode(model, state, a, keys, st, k_cap=k_cap, value_width=width, return_logits=False)

  t0 = time.time()
  prefill_c = jax.jit(prefill).lower(params, prefill_arrays).compile()
  t1 = time.time()
  state_out = jax.eval_shape(prefill, params, prefill_arrays)
  state = jax.tree.map(
    lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state_out, prefill_c.output_shardings
  )
  keys = jax.eval_shape(lambda: jax.vmap(lambda i: jax.random.fold_in(jax.random.key(0), i))(jnp.arange(rows)))
  keys = jax.ShapeDtypeStruct(keys.shape, keys.dtype, sharding=replicated)
  decode_c = jax.jit(decode, donate_argnums=(1,)).lower(params, state, arrays, keys, settings_abstract).compile()
  t2 = time.time()

  leaves = jax.tree_util.tree_leaves_with_path(params)
  weights = sum(_shard_bytes(x, x.sharding) for _, x in leaves)
  read = 0
  for path, x in leaves:
    if getattr(path[0], "key", None) == "token_embed":
      continue  # a step gathers one row per token from the table
    read += _nbytes(x) // _tensor_split(x.sharding, mesh)
  cache = sum(_shard_bytes(x, x.sharding) for x in jax.tree.leaves(state.cache))
  kv_read = cache  # every slot is read every step (masked past a row's length)
  hbm = int(hbm_bytes)
  from p3sim_jax.train.memory_analysis import per_device_bytes

  prefill_mem, decode_mem = per_device_bytes(prefill_c), per_device_bytes(decode_c)
  step_read = read + kv_read
  # Serving keeps every weight and the cache resident while either program runs (the prefill
  # alone does not take the head, so its own total leaves that out): peak = both + the larger
  # program's scratch.
  scratch = max(m["temporaries"] + m["code"] for m in (prefill_mem, decode_mem))
  accessed = _bytes_accessed(decode_c)  # the compiler's count for the decode program (one step)
  peak = weights + cache + scratch
  return dict(
    devices=int(mesh.size),
    mesh=dict(mesh.shape),
    num_samples=num_samples,
    context=context,
    cache_len=cache_len,
    prefill_tokens=n,
    prefill_chunk=chunk,
    weights_bytes=weights,
    kv_cache_bytes=cache,
    weights_plus_kv_gib=round((weights + cache) / 2**30, 3),
    prefill=prefill_mem,
    decode=decode_mem,
    peak_bytes=peak,
    peak_gib=round(peak / 2**30, 3),
    hbm_bytes=hbm,
    fits_hbm=peak <= hbm,
    decode_read_bytes=step_read,
    decode_weight_read_bytes=read,
    decode_step_lower_bound_s=step_read / float(hbm_bandwidth),
    decode_values_per_s_upper_bound=rows * float(hbm_bandwidth) / step_read,
    compiler_decode_bytes_accessed=accessed,
    compiler_decode_step_s=None if accessed is None else accessed / float(hbm_bandwidth),
    compile_s=dict(prefill=round(t1 - t0, 1), decode=round(t2 - t1, 1)),
  )


def markdown_table(cases: list[dict]) -> str:
  """The table of the cases (docs/results.md §5) (GiB per chip; the decode bound in ms per step)."""
  rows = [
    "| slice | S | context | weights | KV cache | peak | fits | decode step >= | values/s <= | compiled step |",
    "|---|---|---|---|---|---|---|---|---|---|",
  ]
  for r in cases:
    rows.append(
      f"| {r['slice']} ({r['devices']} chips) | {r['num_samples']} | {r['context']} | "
      f"{r['weights_bytes'] / 2**30:.2f} | {r['kv_cache_bytes'] / 2**30:.2f} | {r['peak_gib']:.2f} | "
      f"{'yes' if r['fits_hbm'] else 'no'} | {r['decode_step_lower_bound_s'] * 1e3:.2f} ms | "
      f"{r['decode_values_per_s_upper_bound']:.0f} | "
      + ("-" if r.get("compiler_decode_step_s") is None else f"{r['compiler_decode_step_s'] * 1e3:.2f} ms")
      + " |"
    )
  return "\n".join(rows)


def main(argv):
  del argv
  logging.getLogger().setLevel(logging.INFO)
  config = _FLAGS["config"].value
  from jax.experimental import topologies

  from p3sim_jax import parallel
  from p3sim_jax.sequence import Vocabulary
  from p3sim_jax.simulator.build import abstract_psi

  f = flags.FLAGS
  width = max(spec.codebook_size for spec in Vocabulary.from_config(config.sequence).specs.values())
  cases = []
  for slice_name in f.slices:
    devices = list(topologies.get_topology_desc(topology_name=slice_name, platform="tpu").devices)
    mesh = serving_mesh(devices, f.layout, config.mesh)
    model_cfg, graphdef, _ = abstract_psi(config, mesh)
    for length in map(int, f.lengths):
      for s in map(int, f.samples):
        r = plan_case(
          model_cfg,
          graphdef,
          mesh,
          num_samples=s,
          context=length,
          query_tokens=f.query_tokens,
          value_width=width,
          prefill_chunk=f.prefill_chunk,
          length_bucket=f.length_bucket,
          hbm_bytes=int(config.plan.hbm_bytes),
          hbm_bandwidth=f.hbm_bandwidth,
          rules=parallel.rules_from_config(config),
        )
        r.update(slice=slice_name, device_kind=devices[0].device_kind, layout=f.layout)
        logging.info("case %s", json.dumps(r))
        print(
          f"{slice_name} S={s} context={length}: weights {r['weights_bytes'] / 2**30:.2f} GiB + KV "
          f"{r['kv_cache_bytes'] / 2**30:.2f} GiB per chip; compiled peak {r['peak_gib']:.2f} GiB "
          f"(fits {r['fits_hbm']}); decode step >= {r['decode_step_lower_bound_s'] * 1e3:.2f} ms",
          flush=True,
        )
        cases.append(r)
  print(markdown_table(cases))
  print(json.dumps({"params": model_cfg.param_count(), "layout": f.layout, "cases": cases}))


if __name__ == "__main__":
  _define_flags()
  cli.run(main, tpu_compile_only=True)  # libtpu's environment for an absent TPU (process_setup.py)
