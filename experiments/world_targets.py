"""Issue #13's targets for a world_cpu Psi, per benchmark case, and the budget each would need.

    python -m experiments.world_targets --out runs/world/targets \
        --p3sim=8.8e13=runs/world/psi_s_375/eval_p3sim --p3sim=3.5e14=runs/world/psi_s/eval_p3sim \
        --diagnose=8.8e13=runs/world/psi_s_375/diagnose --diagnose=3.5e14=runs/world/psi_s/diagnose \
        --copy_source=runs/world/eval_copy_source --warp_bgfill=runs/world/eval_warp_bgfill \
        --codec_ceiling=runs/world/eval_codec_ceiling

Inputs are `experiments.evaluate --out` directories (aggregate.json, by case) and
`experiments.diagnose` directories (diagnose.json), each p3sim one tagged with the training
FLOPs of its model. The targets, per case (nvs, object, joint):
  psnr            p3sim's PSNR above copy_source's
  lpips           p3sim's LPIPS below copy_source's
  covisible_psnr  p3sim's covisible PSNR within 2 dB of the RGB codec's ceiling on those pixels
  disoccluded     p3sim's disoccluded PSNR at least warp_bgfill's
  rgb_nll         p3sim's teacher-forced NLL of the target RGB values below the copy prior's
A target's *margin* is how far p3sim is on the right side of it (positive: met). Where one is
not met at the largest budget, the margin is fitted as a line in log2(FLOPs) over the budgets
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
  if flops.size < 2:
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


def _load(path: str, name: str) -> dict:
  f = os.path.join(path, name)
  if not os.path.isfile(f):
    raise FileNotFoundError(
      f"{f}: not found (an experiments.{'diagnose' if 'diag' in name else 'evaluate'} --out dir?)"
    )
  with open(f) as fh:
    d = json.load(fh)
  d["_path"] = f
  return d


def _tagged(values: list[str], flag: str) -> dict[float, str]:
  out = {}
  for v in values:
    flops, sep, path = v.partition("=")
    try:
      out[float(flops)] = path
    except ValueError:
      sep = ""
    if not sep or not path:
      raise ValueError(f"--{flag}={v!r}: expected FLOPS=DIR, e.g. 3.5e14=runs/world/psi_s/eval_p3sim")
  return out


def main(argv) -> None:
  del argv
  evals = _tagged(_P3SIM.value, "p3sim")
  diags = _tagged(_DIAGNOSE.value, "diagnose")
  if not evals:
    raise SystemExit("error: at least one --p3sim=FLOPS=DIR")
  if set(diags) - set(evals):
    raise SystemExit(f"error: --diagnose budgets {sorted(set(diags) - set(evals))} have no --p3sim run")
  runs = [
    dict(flops=x, eval=_load(p, "aggregate.json"), diagnose=_load(diags[x], "diagnose.json") if x in diags else None)
    for x, p in evals.items()
  ]
  refs = [_load(f.value, "aggregate.json") for f in (_COPY, _WARP, _CEILING)]
  rep = report(runs, *refs)
  os.makedirs(_OUT.value, exist_ok=True)
  md = markdown(rep)
  with open(os.path.join(_OUT.value, "targets.md"), "w") as f:
    f.write(md)
  with open(os.path.join(_OUT.value, "targets.json"), "w") as f:
    json.dump(rep, f, indent=1)
  write_png(rep, os.path.join(_OUT.value, "targets.png"))
  print(md)
  print(json.dumps({case: {t: r["met"] for t, r in rows.items()} for case, rows in rep.items()}))


if __name__ == "__main__":
  from absl import app, flags

  _P3SIM = flags.DEFINE_multi_string("p3sim", [], "FLOPS=DIR: an experiments.evaluate --out dir of the p3sim predictor")
  _DIAGNOSE = flags.DEFINE_multi_string("diagnose", [], "FLOPS=DIR: an experiments.diagnose --out dir, same budgets")
  _COPY = flags.DEFINE_string("copy_source", None, "experiments.evaluate --out dir of copy_source", required=True)
  _WARP = flags.DEFINE_string("warp_bgfill", None, "experiments.evaluate --out dir of warp_bgfill", required=True)
  _CEILING = flags.DEFINE_string(
    "codec_ceiling", None, "experiments.evaluate --out dir of the codec ceiling", required=True
  )
  _OUT = flags.DEFINE_string("out", "runs/world/targets", "where targets.{json,md,png} go")
  app.run(main)
