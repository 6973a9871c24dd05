"""Scaling study: Psi sizes x FLOP budgets on the world_cpu recipe, held-out loss vs FLOPs.

    python -m experiments.scaling --workdir runs/world/study            # s, m, l x 3 budgets
    python -m experiments.scaling --workdir runs/world/study --sizes=s,m --budgets=5e13,1e14,2e14
    python -m experiments.scaling --workdir runs/world/study --report   # table + PNG only

Each size trains once per budget ladder with the Warmup-Stable-Decay schedule and its
cheap branch points (the reason WSD suits a study): one run to the largest budget, which
decays over its last `decay` fraction; every smaller budget B branches from that run's
checkpoint at (1 - decay) * B and decays to B on its own. Up to the branch point the
learning rate, the data order and so the parameters are those of a run planned for B from
the start, so B's final loss is what a dedicated run would reach, for a fraction of its
cost. Budgets double (B, 2B, 4B, ...), so every branch point is a checkpoint step.

Every run is `python -m experiments.pretrain` in its own workdir (resumable: a finished
run is skipped). The report (study.json, study.md, study.png) has, per (size, budget): the
final training loss (mean of the last logged steps), the held-out loss (clips never
trained on; config.heldout), per-modality held-out losses, FLOPs, steps and wall time.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time

from absl import app, flags

SIZES = flags.DEFINE_list("sizes", ["s", "m", "l"], "world_cpu variants to train")
BUDGETS = flags.DEFINE_list("budgets", ["3e13", "6e13", "1.2e14"], "training FLOPs, each twice the previous")
WORKDIR = flags.DEFINE_string("workdir", "runs/world/study", "study directory (one workdir per run)")
CONFIG = flags.DEFINE_string("config", "experiments/configs/world_cpu.py", "recipe config file")
DECAY = flags.DEFINE_float("decay", 0.2, "fraction of each budget spent decaying the learning rate")
CPU_DEVICES = flags.DEFINE_integer("cpu_devices", 1, "pretrain --cpu_devices")
REPORT = flags.DEFINE_bool("report", False, "only (re)write the report from finished runs")
OVERRIDES = flags.DEFINE_multi_string("override", [], "extra --config.X=Y for every run")


def ladder(flops_per_step: float, budgets: list[float], decay: float) -> list[dict]:
  """Steps, branch step and decay length per budget (budgets double; steps rounded so that
  every branch point is a multiple of the smallest one)."""
  budgets = sorted(float(b) for b in budgets)
  for a, b in zip(budgets, budgets[1:]):
    if abs(b / a - 2.0) > 1e-6:
      raise ValueError(f"budgets must double ({budgets}): branch points must be checkpoint steps")
  unit = 10  # steps of the smallest budget are a multiple of 10 / decay-compatible
  n = max(unit, int(round(budgets[0] / flops_per_step / unit)) * unit)
  out = []
  for k, b in enumerate(budgets):
    steps = n * 2**k
    stable = int(round(steps * (1.0 - decay)))
    out.append(dict(budget=b, steps=steps, branch=stable, decay_steps=steps - stable, flops=steps * flops_per_step))
  return out


def _size_config(size: str):
  from experiments.cli import load_config_file

  return load_config_file(f"{CONFIG.value}:{size}")


def _run(workdir: str, size: str, rung: dict, every: int, keep: int) -> float:
  if os.path.exists(os.path.join(workdir, "checkpoints", str(rung["steps"]))):
    return 0.0
  cmd = [
    sys.executable,
    "-m",
    "experiments.pretrain",
    f"--config={CONFIG.value}:{size}",
    f"--workdir={workdir}",
    f"--cpu_devices={CPU_DEVICES.value}",
    f"--config.train.steps={rung['steps']}",
    f"--config.schedule.total_steps={rung['steps']}",
    f"--config.schedule.decay_steps={rung['decay_steps']}",
    f"--config.checkpoint.every={every}",
    f"--config.checkpoint.keep={keep}",
    *[f"--config.{o}" for o in OVERRIDES.value],
  ]
  os.makedirs(workdir, exist_ok=True)
  logging.info("run %s", " ".join(cmd[2:]))
  t0 = time.time()
  with open(os.path.join(workdir, "pretrain.log"), "a") as log:
    subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
  return time.time() - t0


def _branch(stable_dir: str, branch_dir: str, step: int) -> None:
  """A new workdir whose latest checkpoint is the stable run's at `step` (same config)."""
  dst = os.path.join(branch_dir, "checkpoints", str(step))
  if os.path.exists(dst) or os.path.exists(os.path.join(branch_dir, "checkpoints")):
    return
  os.makedirs(os.path.dirname(dst), exist_ok=True)
  shutil.copytree(os.path.join(stable_dir, "checkpoints", str(step)), dst)
  shutil.copy(os.path.join(stable_dir, "config.json"), os.path.join(branch_dir, "config.json"))


def _rows(workdir: str) -> list[dict]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  rows = {}
  for line in open(path):
    if line.strip():
      r = json.loads(line)
      rows[r["step"]] = {**rows.get(r["step"], {}), **r}
  return [rows[s] for s in sorted(rows)]


def summarize(workdir: str, rung: dict, size: str, flops_per_step: float, seconds: float) -> dict | None:
  rows = _rows(workdir)
  if not rows or rows[-1]["step"] < rung["steps"]:
    return None
  last = rows[-1]
  every = rows[-1]["step"] - rows[-2]["step"] if len(rows) > 1 else 1  # a short branch may log once
  train = [r["loss"] for r in rows if r["step"] > rung["steps"] - 3 * max(1, every)]
  out = dict(
    size=size,
    budget=rung["budget"],
    flops=rung["steps"] * flops_per_step,
    steps=rung["steps"],
    tokens=None,
    train_loss=sum(train) / len(train),
    heldout_loss=last.get("heldout/loss"),
    seconds=seconds,
  )
  out.update({k: v for k, v in last.items() if k.startswith("heldout/loss/")})
  return out


def write_report(study: str, results: list[dict], curves: dict) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  with open(os.path.join(study, "study.json"), "w") as f:
    json.dump(dict(results=results), f, indent=1)
  lines = [
    "| size | params | budget (FLOPs) | steps | tokens | train loss | held-out loss | held-out rgb | held-out depth | wall (min) |",
    "|---|---|---|---|---|---|---|---|---|---|",
  ]
  for r in results:
    rgb = r.get("heldout/loss/rgb_value", r.get("heldout/loss/rgb"))
    depth = r.get("heldout/loss/depth_value", r.get("heldout/loss/depth"))
    fmt = lambda x: "-" if x is None else f"{x:.3f}"
    lines.append(
      f"| {r['size']} | {r['params'] / 1e6:.1f}M | {r['flops']:.2e} | {r['steps']} | {r['tokens'] / 1e6:.1f}M | "
      f"{r['train_loss']:.3f} | {fmt(r['heldout_loss'])} | {fmt(rgb)} | {fmt(depth)} | {r['seconds'] / 60:.1f} |"
    )
  with open(os.path.join(study, "study.md"), "w") as f:
    f.write("\n".join(lines) + "\n")
  fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
  for size, (xs, held, xs_t, train) in curves.items():
    (line,) = ax2.plot(xs, held, "-", label=f"{size} held-out")
    ax2.plot(xs_t, train, ":", color=line.get_color(), label=f"{size} train")
  for size in dict.fromkeys(r["size"] for r in results):
    pts = sorted((r["flops"], r["heldout_loss"]) for r in results if r["size"] == size and r["heldout_loss"])
    if pts:
      ax.plot(*zip(*pts), "o-", label=f"{size} ({next(r['params'] for r in results if r['size'] == size) / 1e6:.1f}M)")
  for a, title in ((ax, "held-out loss at the end of each budget (decayed)"), (ax2, "largest-budget runs")):
    a.set_xscale("log"), a.set_xlabel("training FLOPs"), a.set_ylabel("cross entropy per value token (nats)")
    a.set_title(title), a.grid(alpha=0.3, which="both"), a.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(os.path.join(study, "study.png"), dpi=110)
  plt.close(fig)


def main(argv):
  del argv
  logging.getLogger().setLevel(logging.INFO)
  from p3sim_jax.model import PsiConfig
  from p3sim_jax.train import flops

  study = WORKDIR.value
  budgets = [float(b) for b in BUDGETS.value]
  results, curves, timings = [], {}, {}
  tpath = os.path.join(study, "timings.json")
  if os.path.exists(tpath):
    timings = json.load(open(tpath))
  for size in SIZES.value:
    config = _size_config(size)
    model_cfg = PsiConfig.from_config(config.model)
    fps = flops.flops_per_step(model_cfg, int(config.data.global_batch), int(config.sequence.length))
    params = model_cfg.param_count()
    rungs = ladder(fps, budgets, DECAY.value)
    every = rungs[0]["branch"]
    top = rungs[-1]
    stable_dir = os.path.join(study, f"{size}_{top['budget']:.2g}")
    logging.info("size %s: %.1fM params, %.1f GFLOP/step, ladder %s", size, params / 1e6, fps / 1e9, rungs)
    if not REPORT.value:
      t = _run(stable_dir, size, top, every, keep=100)
      timings[stable_dir] = timings.get(stable_dir, 0.0) + t
    warmup = int(config.schedule.warmup_steps)
    for rung in rungs:
      if rung["steps"] < warmup + rung["decay_steps"]:  # no WSD run fits: warm-up + decay > budget
        logging.warning(
          "size %s: budget %.2g is %d steps, less than warm-up + decay; skipped", size, rung["budget"], rung["steps"]
        )
        continue
      wd = stable_dir if rung is top else os.path.join(study, f"{size}_{rung['budget']:.2g}")
      if rung is not top and not REPORT.value:
        _branch(stable_dir, wd, rung["branch"])
        timings[wd] = timings.get(wd, 0.0) + _run(wd, size, rung, every, keep=2)
      os.makedirs(study, exist_ok=True)
      with open(tpath, "w") as f:
        json.dump(timings, f)
      # wall time of a branch: its own decay, plus the stable run's time up to the branch point
      secs = timings.get(wd, 0.0) + (
        timings.get(stable_dir, 0.0) * rung["branch"] / top["steps"] if rung is not top else 0.0
      )
      r = summarize(wd, rung, size, fps, secs)
      if r is not None:
        r["params"] = params
        r["tokens"] = rung["steps"] * int(config.data.global_batch) * int(config.sequence.length)
        results.append(r)
    rows = _rows(stable_dir)
    held = [(r["step"] * fps, r["heldout/loss"]) for r in rows if "heldout/loss" in r]
    train = [(r["step"] * fps, r["loss"]) for r in rows if "loss" in r]
    if held:
      curves[size] = ([x for x, _ in held], [y for _, y in held], [x for x, _ in train], [y for _, y in train])
    write_report(study, results, curves)
  print(open(os.path.join(study, "study.md")).read())
  print(json.dumps(dict(results=results)))


if __name__ == "__main__":
  app.run(main)
