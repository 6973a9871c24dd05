"""Ahead-of-time plan: compile the real train step for a TPU topology on this (CPU) host.

    make plan-env                     # libtpu, the TPU compiler, in its own .venv-plan (never the CPU env)
    python -m experiments.plan --config experiments/configs/p3sim_7b_v5e256.py

Like MaxText's train_compile.py: jax.experimental.topologies gives the topology's abstract
devices (256 for v5e:16x16), the mesh is built on them, the train step is lowered with
abstract inputs (jax.ShapeDtypeStruct with shardings) and compiled by libtpu; the compiled
program's memory and cost analyses are read back. Nothing runs and no TPU is needed.

One JSON object per curriculum phase (4096, then the 8192 phase) is logged; the last line
printed is one JSON object with both phases and the headline numbers:
  params, flops_per_step (compiler cost analysis x devices, with the analytic model FLOPs
  beside it), per_device_bytes (arguments, outputs, temporaries, total), fits_hbm, and
  the step time projected at plan.projected_mfu.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time

from absl import flags

from experiments import cli

CONFIG = cli.define_config("p3sim_7b_v5e256")
TOPOLOGY = flags.DEFINE_string("topology", None, "Override config.plan.topology (e.g. v5e:16x16).")
PHASES = flags.DEFINE_list("phases", None, "Sequence lengths to compile (default: both phases).")
DUMP = flags.DEFINE_string("dump_hlo", None, "Directory for the optimized HLO text (optional).")


def _hbm_oom_bytes(msg: str) -> dict:
  """Numbers from a CompileTimeHbmOom message ('Used 37.0G of 15.75G hbm. Exceeded ...')."""
  out = {}
  m = re.search(r"Used ([\d.]+)([KMGT])? of ([\d.]+)([KMGT])? hbm", msg)
  if m:
    scale = dict(K=2**10, M=2**20, G=2**30, T=2**40)
    out["wanted_bytes"] = int(float(m.group(1)) * scale.get(m.group(2) or "", 1))
    out["hbm_bytes"] = int(float(m.group(3)) * scale.get(m.group(4) or "", 1))
  return out


def compile_phase(config, setup, seq_len: int, micro: int) -> dict:
  from p3sim_jax.train import chips
  from p3sim_jax.train import flops as flops_lib
  from p3sim_jax.train.loop import _train_cfg_for
  from p3sim_jax.train.step import abstract_batch, jit_train_step

  gb = int(config.data.global_batch)
  n = setup.mesh.size
  step = jit_train_step(setup, _train_cfg_for(config, micro), config.schedule)
  t0 = time.time()
  lowered = step.lower(setup.abstract_state(), abstract_batch(setup, gb, seq_len))
  t1 = time.time()
  logging.info(
    "seq_len %d: lowered in %.1fs; compiling for %d %s devices (minutes)...",
    seq_len,
    t1 - t0,
    n,
    setup.mesh.devices.flat[0].device_kind,
  )
  analytic = flops_lib.flops_per_step(setup.model_cfg, gb, seq_len)
  analytic_palm = flops_lib.flops_per_step(setup.model_cfg, gb, seq_len, causal=False)
  peak = chips.peak_flops_per_device(setup.mesh.devices.flat[0].device_kind, override=config.plan.peak_flops_per_device)
  res = {
    "seq_len": seq_len,
    "microbatches": micro,
    "global_batch": gb,
    "tokens_per_step": gb * seq_len,
    "analytic_model_flops_per_step": analytic,
    "analytic_model_flops_per_step_palm": analytic_palm,
  }
  try:
    compiled = lowered.compile()
  except Exception as e:  # CompileTimeHbmOom and friends: report what it wanted
    msg = str(e)
    res.update(compiled=False, error=msg.splitlines()[0][:400], fits_hbm=False, **_hbm_oom_bytes(msg))
    return res
  res["compile_s"] = round(time.time() - t1, 1)
  from p3sim_jax.train.memory_analysis import per_device_bytes

  per_device = per_device_bytes(compiled)
  total = per_device["total"]
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  dev_flops = float(cost.get("flops", 0.0)) if cost else 0.0
  hbm = int(config.plan.hbm_bytes)
  mfu = float(config.plan.projected_mfu)
  res.update(
    compiled=True,
    per_device_bytes=per_device,
    per_device_gib=round(total / 2**30, 3),
    hbm_bytes=hbm,
    fits_hbm=total <= hbm,
    compiler_flops_per_step=dev_flops * n,
    compiler_flops_per_device=dev_flops,
    compiler_bytes_accessed_per_device=float(cost.get("bytes accessed", 0.0)) if cost else 0.0,
    projected_mfu=mfu,
    projected_step_s=analytic / (n * peak * mfu),
    projected_tokens_per_s=gb * seq_len / (analytic / (n * peak * mfu)),
  )
  if DUMP.value:
    os.makedirs(DUMP.value, exist_ok=True)
    with open(os.path.join(DUMP.value, f"train_step_{seq_len}.hlo.txt"), "w") as f:
      f.write(compiled.as_text())
  return res


def main(argv):
  del argv
  logging.getLogger().setLevel(logging.INFO)
  config = CONFIG.value
  from jax.experimental import topologies

  from p3sim_jax.train import sharding as sharding_lib
  from p3sim_jax.train.loop import microbatches_for
  from p3sim_jax.train.state import build

  topo_name = TOPOLOGY.value or config.plan.topology
  t0 = time.time()
  topo = topologies.get_topology_desc(topology_name=topo_name, platform="tpu")
  devices = list(topo.devices)
  logging.info(
    "topology %s: %d devices (%s) in %.1fs", topo_name, len(devices), devices[0].device_kind, time.time() - t0
  )
  mesh = sharding_lib.make_mesh(config.mesh, devices)
  setup = build(config, mesh)
  gb = int(config.data.global_batch)
  lengths = [int(config.sequence.length)]
  if config.data.final_seq_len:
    lengths.append(int(config.data.final_seq_len))
  if PHASES.value:
    lengths = [int(x) for x in PHASES.value]
  phases = []
  for seq_len in lengths:
    micro = microbatches_for(config, seq_len)
    sharding_lib.check_batch(gb, micro, mesh)
    r = compile_phase(config, setup, seq_len, micro)
    logging.info("phase %s", json.dumps(r))
    phases.append(r)
  cfg = setup.model_cfg
  first = phases[0]
  summary = {
    "topology": topo_name,
    "devices": len(devices),
    "device_kind": devices[0].device_kind,
    "mesh": dict(mesh.shape),
    "params": cfg.param_count(),
    "params_non_embedding": cfg.param_count(include_embeddings=False),
    "flops_per_step": first.get("compiler_flops_per_step"),
    "analytic_flops_per_step": first["analytic_model_flops_per_step"],
    "per_device_bytes": first.get("per_device_bytes"),
    "fits_hbm": all(p.get("fits_hbm") for p in phases),
    "projected_step_s": first.get("projected_step_s"),
    "projected_mfu": first.get("projected_mfu"),
    "remat": cfg.remat,
    "attention": "splash (TPU)" if cfg.attention == "auto" else cfg.attention,
    "phases": phases,
  }
  print(json.dumps(summary))


if __name__ == "__main__":
  cli.run(main, tpu_compile_only=True)
