"""Where p3sim's covisible PSNR loses to the forward warp: Gamma's colour, or the pixels it leaves.

  python -m experiments.bench.covisible_gap --data runs/val_data \
      --predictions runs/val/default      # an experiments.evaluate --out folder of p3sim

On the synthetic benchmark's covisible pixels (visible in the source by the true geometry), per
case:
1. Gamma's colour against the forward warp's (geometry.forward_warp, no fill) on the pixels both
   colour (rgb_valid, not a warp hole): is the render itself below the warp?
2. The share of covisible pixels that the composite does not take from Gamma (neither its
   evidence pixels, under the default EvidenceRule, nor, composite="observed", the observed surface behind hidden space), by
   Gamma's first hit there (geometry.conditioning.HIT_*), and the warp's PSNR on them.
3. With --predictions: the prediction's PSNR (pooled over the case's pixels) on every, the
   covisible and the disoccluded pixels, and the same with the composite's point-splat fallback
   (geometry.splat_fallback.composite_fallback: the source's splat on the pixels Gamma does not
   colour itself where it has one, the first hit is not an object of unknown motion, and, where
   Gamma hits a surface, the splat's depth agrees with Gamma's, 3%; and in front of the surface
   behind hidden space) pasted on the saved 8-bit PNGs: what
   SimulatorConfig.composite_fallback="splat" adds to predictions made without it (on
   predictions made with it, nothing).
Prints a table; the last line is JSON.
"""

from __future__ import annotations

import json

from absl import app, flags

DATA = flags.DEFINE_string("data", None, "a synthetic benchmark folder (experiments.evaluate --data)", required=True)
PREDICTIONS = flags.DEFINE_string("predictions", "", "an experiments.evaluate --out folder (items.jsonl, predictions/)")
CASES = flags.DEFINE_list("cases", ["nvs", "object", "joint"], "cases with known motion")


def main(argv):
  del argv
  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.covisible_gap import KINDS, item_figures, pooled_psnr
  from p3sim_jax.eval.image_io import read_rgb
  from p3sim_jax.eval.runner import saved_predictions
  from p3sim_jax.eval.synthetic import SyntheticBenchmark

  bench = SyntheticBenchmark(DATA.value, load_clip, target_frames=(3, -1))
  saved = saved_predictions(PREDICTIONS.value) if PREDICTIONS.value else {}
  cases: dict = {}
  for name in bench.item_names():
    case = name.split("/")[0]
    if case not in CASES.value:
      continue
    prediction = None
    if PREDICTIONS.value:
      if name not in saved:
        raise SystemExit(f"{PREDICTIONS.value}: no prediction for {name}")
      prediction = read_rgb(saved[name])
    fig = item_figures(bench.load(name), prediction)
    acc = cases.setdefault(case, {})
    for k, v in fig.items():
      acc[k] = tuple(a + b for a, b in zip(acc.get(k, (0.0, 0)), v)) if isinstance(v, tuple) else acc.get(k, 0) + v
  summary = {}
  for case, a in cases.items():
    s = {
      "gamma_psnr_both": pooled_psnr(*a["gamma_both"]),
      "warp_psnr_both": pooled_psnr(*a["warp_both"]),
      "rest_share": a["rest_px"] / a["covisible_px"],
      "warp_psnr_rest": pooled_psnr(*a["warp_rest"]),
      **{f"rest_{k}_share": a[f"rest_{k}_px"] / a["covisible_px"] for k in KINDS},
    }
    if PREDICTIONS.value:
      for region in ("all", "covisible", "disoccluded"):
        s[f"pred_{region}"], s[f"splat_{region}"] = (
          pooled_psnr(*a[f"pred_{region}"]),
          pooled_psnr(*a[f"splat_{region}"]),
        )
      s["fallback_share"] = a["fallback_px"] / a["pixels"]
    summary[case] = s
  print(
    "| case | Gamma / warp where both colour | covisible left by the composite (undersurface / nothing / behind) | warp there |"
  )
  print("|---|---|---|---|")
  for case, s in summary.items():
    print(
      f"| {case} | {s['gamma_psnr_both']:.2f} / {s['warp_psnr_both']:.2f} | {100 * s['rest_share']:.2f}% "
      f"({100 * s['rest_undersurface_share']:.2f} / {100 * s['rest_nothing_share']:.2f} / "
      f"{100 * s['rest_behind_surface_share']:.2f}) | {s['warp_psnr_rest']:.2f} |"
    )
  if PREDICTIONS.value:
    print("\n| case | prediction: all / covisible / disoccluded | with the splat fallback | pixels it fills |")
    print("|---|---|---|---|")
    for case, s in summary.items():
      print(
        f"| {case} | {s['pred_all']:.2f} / {s['pred_covisible']:.2f} / {s['pred_disoccluded']:.2f} | "
        f"{s['splat_all']:.2f} / {s['splat_covisible']:.2f} / {s['splat_disoccluded']:.2f} | {100 * s['fallback_share']:.2f}% |"
      )
  print(json.dumps({c: {k: round(v, 4) for k, v in s.items()} for c, s in summary.items()}))


if __name__ == "__main__":
  app.run(main)
