"""Issue #13's targets for a world_cpu Psi, per benchmark case, and the budget each would need.

    python -m experiments.world_targets --run runs/world/psi_s_375 --run runs/world/psi_s \
        --refs runs/world --out runs/world/targets

Each --run is a pretraining workdir that `make world-eval` has scored: RUN/eval_p3sim_greedy
(`experiments.evaluate --out`, --eval_name to pick another) and, where present, RUN/diagnose
(`experiments.diagnose`). Its training FLOPs are its model's FLOPs per step (the PaLM formula,
as the scaling study) times its latest checkpoint's step. --refs holds the references'
evaluations: eval_copy_source, eval_warp_bgfill and eval_codec_ceiling (the RGB codec's
reconstruction of the true targets). The targets, per case (nvs, object, joint):
  psnr            p3sim's PSNR above copy_source's
  lpips           p3sim's LPIPS below copy_source's
  covisible_psnr  p3sim's covisible PSNR within 2 dB of the RGB codec's ceiling on those pixels
  disoccluded     p3sim's disoccluded PSNR at least warp_bgfill's
  rgb_nll         p3sim's teacher-forced NLL of the target RGB values below the copy prior's
A target's *margin* is how far p3sim is on the right side of it (positive: met). Where one is
not met at the largest budget, the margin is fitted as a line in log2(FLOPs) over the runs
given (its slope is the gain per doubling of compute) and the budget where the line crosses
zero is reported: an extrapolation of the local slope, not a promise. Two cases get no
budget: a margin that does not improve with compute, and a target that the codec's own
reconstruction of the truth fails (the codec ceiling bounds what any Psi can reach through it).
Writes targets.json, targets.md and targets.png (margins against FLOPs, per target) to --out.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

CASES = ("nvs", "object", "joint")
COVISIBLE_SLACK_DB = 2.0
TARGETS = {
  "psnr": "PSNR above copy_source",
  "lpips": "LPIPS below copy_source",
  "covisible_psnr": f"covisible PSNR within {COVISIBLE_SLACK_DB:g} dB of the codec ceiling",
  "disoccluded": "disoccluded PSNR at least warp_bgfill's",
  "rgb_nll": "target-RGB NLL below the copy prior's",
}


def fit_per_doubling(flops, values) -> tuple[float, float]:
  """Least-squares line value = a + b * log2(flops): (a, b); b is the change per doubling."""
  x = np.log2(np.asarray(flops, np.float64))
  y = np.asarray(values, np.float64)
  if x.size < 2 or np.ptp(x) == 0:
    raise ValueError(f"a slope needs at least two distinct budgets, got {list(flops)}")
  b, a = np.polyfit(x, y, 1)
  return float(a), float(b)


def budget_to_reach_zero(flops, margins) -> float | None:
  """FLOPs at which the fitted margin line crosses 0 (None: it does not improve with compute,
  or there is one budget only). A margin already >= 0 at the largest budget needs no more."""
  order = np.argsort(flops)
  flops, margins = np.asarray(flops, np.float64)[order], np.asarray(margins, np.float64)[order]
  if margins[-1] >= 0:
    return float(flops[-1])
  if np.unique(flops).size < 2:  # no slope (fit_per_doubling's condition)
    return None
  a, b = fit_per_doubling(flops, margins)
  if b <= 0:
    return None
  return float(2.0 ** (-a / b))


def _case(agg: dict, case: str) -> dict:
  groups = agg.get("by_group") or {}
  if case not in groups:
    raise ValueError(f"{agg.get('_path', 'aggregate')}: no case {case!r} (has {sorted(groups)})")
  return groups[case]


def margins(
  p3sim: dict, copy_source: dict, warp_bgfill: dict, ceiling: dict, diagnose: dict | None, case: str
) -> dict[str, float | None]:
  """Each target's margin for one case (positive: met); rgb_nll is None without diagnostics."""
  p, c, w, k = (_case(a, case) for a in (p3sim, copy_source, warp_bgfill, ceiling))
  out = {
    "psnr": p["psnr"] - c["psnr"],
    "lpips": c["lpips"] - p["lpips"],
    "covisible_psnr": p["covisible_psnr"] - (k["covisible_psnr"] - COVISIBLE_SLACK_DB),
    "disoccluded": p["disoccluded_psnr"] - w["disoccluded_psnr"],
    "rgb_nll": None,
  }
  if diagnose is not None:
    row = diagnose["tables"][f"case:{case}"]["rgb"]["all"]
    out["rgb_nll"] = row["copy_nll"] - row["model_nll"]
  return out


def ceiling_bounds(copy_source: dict, warp_bgfill: dict, ceiling: dict, case: str) -> dict[str, bool]:
  """Targets that the codec's reconstruction of the truth itself fails: no Psi reaches them."""
  c, w, k = (_case(a, case) for a in (copy_source, warp_bgfill, ceiling))
  return {
    "psnr": k["psnr"] <= c["psnr"],
    "lpips": k["lpips"] >= c["lpips"],
    "covisible_psnr": False,
    "disoccluded": k["disoccluded_psnr"] < w["disoccluded_psnr"],
    "rgb_nll": False,
  }


def report(runs: list[dict], copy_source: dict, warp_bgfill: dict, ceiling: dict) -> dict:
  """runs: [{"flops", "eval": aggregate, "diagnose": diagnose.json or None}] -> per case and
  target: the margins per budget, whether met at the largest, and the budget it would need."""
  runs = sorted(runs, key=lambda r: r["flops"])
  out = {}
  for case in CASES:
    per_run = [margins(r["eval"], copy_source, warp_bgfill, ceiling, r.get("diagnose"), case) for r in runs]
    bounds = ceiling_bounds(copy_source, warp_bgfill, ceiling, case)
    rows = {}
    for t in TARGETS:
      pts = [(r["flops"], m[t]) for r, m in zip(runs, per_run) if m[t] is not None]
      if not pts:
        continue
      xs, ms = zip(*pts)
      slope = fit_per_doubling(xs, ms)[1] if len(set(xs)) >= 2 else None
      met = ms[-1] >= 0
      need = None if bounds[t] and not met else budget_to_reach_zero(xs, ms)
      rows[t] = dict(
        flops=list(xs),
        margins=[round(m, 4) for m in ms],
        met=met,
        slope_per_doubling=slope,
        bounded_by_codec=bounds[t],
        budget_needed=need,
      )
    out[case] = rows
  return out


def markdown(rep: dict) -> str:
  lines = [
    "| case | target | margin at each budget (FLOPs) | met | gain per doubling | budget needed |",
    "|---|---|---|---|---|---|",
  ]
  for case, rows in rep.items():
    for t, r in rows.items():
      pts = ", ".join(f"{m:+.3f} ({x:.1e})" for x, m in zip(r["flops"], r["margins"]))
      slope = "-" if r["slope_per_doubling"] is None else f"{r['slope_per_doubling']:+.3f}"
      if r["met"]:
        need = "met"
      elif r["bounded_by_codec"]:
        need = "not through this codec (its ceiling fails it)"
      elif r["slope_per_doubling"] is None:
        need = "one budget: no slope to extrapolate"
      elif r["budget_needed"] is None:
        need = "not on this curve (no gain with compute)"
      else:
        need = f"~{r['budget_needed']:.1e} ({math.log2(r['budget_needed'] / r['flops'][-1]):.1f} doublings)"
      lines.append(f"| {case} | {TARGETS[t]} | {pts} | {'yes' if r['met'] else 'no'} | {slope} | {need} |")
  return "\n".join(lines) + "\n"


def write_png(rep: dict, path: str) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  fig, axes = plt.subplots(1, len(TARGETS), figsize=(4 * len(TARGETS), 3.6), squeeze=False)
  for ax, t in zip(axes[0], TARGETS):
    for case, rows in rep.items():
      if t in rows:
        ax.plot(rows[t]["flops"], rows[t]["margins"], "o-", label=case)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xscale("log"), ax.set_xlabel("training FLOPs"), ax.set_title(TARGETS[t], fontsize=9)
    ax.grid(alpha=0.3, which="both"), ax.legend(fontsize=7)
  axes[0][0].set_ylabel("margin (positive: target met)")
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def _load(path: str) -> dict:
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: not found (run make world-eval, or experiments.evaluate/diagnose --out)")
  with open(path) as fh:
    d = json.load(fh)
  d["_path"] = path
  return d


def run_flops(workdir: str) -> float:
  """Training FLOPs of a pretraining run: FLOPs per step of its model x its latest checkpoint step."""
  from ml_collections import ConfigDict

  from p3sim_jax.model import PsiConfig
  from p3sim_jax.simulator.build import latest_step
  from p3sim_jax.train import flops, run_config

  full = ConfigDict(_load(os.path.join(workdir, run_config.FILE))["full"])
  step = latest_step(workdir)
  if not step:
    raise FileNotFoundError(f"{os.path.join(workdir, 'checkpoints')}: no checkpoint")
  per_step = flops.flops_per_step(
    PsiConfig.from_config(full.model), int(full.data.global_batch), int(full.sequence.length)
  )
  return per_step * step


def main(argv) -> None:
  del argv
  if not _RUN.value:
    raise SystemExit("error: at least one --run=WORKDIR")
  runs = []
  for wd in _RUN.value:
    diag = os.path.join(wd, "diagnose", "diagnose.json")
    runs.append(
      dict(
        workdir=wd,
        flops=run_flops(wd),
        eval=_load(os.path.join(wd, _EVAL_NAME.value, "aggregate.json")),
        diagnose=_load(diag) if os.path.isfile(diag) else None,
      )
    )
  refs = [
    _load(os.path.join(_REFS.value, f"eval_{n}", "aggregate.json"))
    for n in ("copy_source", "warp_bgfill", "codec_ceiling")
  ]
  rep = report(runs, *refs)
  os.makedirs(_OUT.value, exist_ok=True)
  md = markdown(rep)
  with open(os.path.join(_OUT.value, "targets.md"), "w") as f:
    f.write(md)
  with open(os.path.join(_OUT.value, "targets.json"), "w") as f:
    json.dump(dict(runs={r["workdir"]: r["flops"] for r in runs}, targets=rep), f, indent=1)
  write_png(rep, os.path.join(_OUT.value, "targets.png"))
  print(md)
  print(json.dumps({case: {t: r["met"] for t, r in rows.items()} for case, rows in rep.items()}))


if __name__ == "__main__":
  from absl import app, flags

  _RUN = flags.DEFINE_multi_string("run", [], "a pretraining workdir scored by make world-eval (repeat per budget)")
  _EVAL_NAME = flags.DEFINE_string("eval_name", "eval_p3sim_greedy", "the p3sim evaluation's directory in each run")
  _REFS = flags.DEFINE_string("refs", "runs/world", "holds eval_copy_source, eval_warp_bgfill, eval_codec_ceiling")
  _OUT = flags.DEFINE_string("out", "runs/world/targets", "where targets.{json,md,png} go")
  app.run(main)
