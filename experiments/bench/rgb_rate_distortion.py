"""Where an RGB tokenizer sits against JPEG and WebP at the same bits per pixel.

  python -m experiments.bench.rgb_rate_distortion --codec runs/hlq_rgb/codec --out runs/hlq_rgb/rd
  python -m experiments.bench.rgb_rate_distortion --codec C --config experiments/configs/hlq_rgb.py:quick

The HLQ RGB tokenizer spends n_codes * log2(prod(levels)) bits per 16x16 patch (4 codes of
64,000 values: 0.249 bits per pixel). Frame sets, each at every --sizes px:
  synthetic  the tokenizer config's held-out synthetic frames (rendered at that size);
  photos     the real photos that ship with scikit-image and scikit-learn (centre squares,
             data_pipeline/images/sample_photos.py): none is in any training set here.
For each set JPEG (PIL, 4:2:0, qualities --jpeg_qualities) and WebP (PIL/libwebp, lossy,
--webp_qualities) give a curve of (bits per pixel from the encoded file's size, headers
included; mean per-frame PSNR; mean LPIPS). The codec (--codec) gives its point, each
format's PSNR and LPIPS read off its curve at the codec's bits per pixel (linear in bpp; a
rate below the format's lowest is reported as such), and its codebook usage: per code
position the perplexity exp(H) of the codes it used over the set and the share of the
codebook it never used (dead codes; few frames use few codes, so read it beside the number
of patches). The anchors' published figures (Open-MAGVIT2 at 16x16 downsampling, ImageNet,
2^18 codes, about 0.07 bpp: 21.9 dB at 256 px and 25.1 dB at 128 px) are printed beside
them; they are on ImageNet, not on these frames.

Writes to --out: rd.json, rd_curves.png (PSNR and LPIPS against bpp per set and size) and
recon_grid.png (originals, the codec, and JPEG and WebP at the nearest rate). The last line
printed is one JSON object.
"""

from __future__ import annotations

import io
import json
import math
import os

import numpy as np
from absl import flags

from experiments import cli

_CONFIG = cli.define_config("hlq_rgb")
_CODEC = flags.DEFINE_string("codec", None, "an HLQ RGB codec directory to place on the curves")
_OUT = flags.DEFINE_string("out", None, "directory for rd.json and the figures (default: none)")
_SIZES = flags.DEFINE_list("sizes", ["128", "256"], "square frame sizes")
_SETS = flags.DEFINE_list("sets", ["synthetic", "photos"], "frame sets")
_JPEG_Q = flags.DEFINE_list("jpeg_qualities", ["1", "3", "5", "10", "20", "30", "50", "70", "85", "95"], "JPEG")
_WEBP_Q = flags.DEFINE_list("webp_qualities", ["0", "2", "5", "10", "20", "30", "50", "70", "85", "95"], "WebP")
_LPIPS = flags.DEFINE_boolean("lpips", True, "also LPIPS (AlexNet) of every point")

ANCHORS = {  # published, ImageNet val, 16x16 downsampling, 2^18 codes (~0.07 bpp)
  "Open-MAGVIT2": {128: 25.1, 256: 21.9, "bpp": 18 / 256},
}


def psnr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """Per-frame PSNR (dB) of (N, H, W, 3) arrays in [0, 1]."""
  mse = np.maximum(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2, axis=(1, 2, 3)), 1e-12)
  return 10.0 * np.log10(1.0 / mse)


def encode_decode(frames: np.ndarray, fmt: str, quality: int) -> tuple[np.ndarray, np.ndarray]:
  """-> (bits per pixel per frame, from the whole file; decoded frames in [0, 1])."""
  from PIL import Image

  bpp, out = [], []
  for f in frames:
    x = np.round(np.clip(f, 0.0, 1.0) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    if fmt == "jpeg":
      Image.fromarray(x).save(buf, format="JPEG", quality=quality)
    elif fmt == "webp":
      Image.fromarray(x).save(buf, format="WEBP", quality=quality, method=6)
    else:
      raise ValueError(f"unknown format {fmt!r}")
    bpp.append(8.0 * buf.tell() / (x.shape[0] * x.shape[1]))
    out.append(np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"), np.float32) / 255.0)
  return np.asarray(bpp), np.stack(out)


def jpeg_point(frames: np.ndarray, quality: int) -> tuple[float, float]:
  """(mean bits per pixel, mean per-frame PSNR in dB) of JPEG at `quality`."""
  bpp, dec = encode_decode(frames, "jpeg", quality)
  return float(np.mean(bpp)), float(np.mean(psnr(dec, frames)))


def format_curve(frames, fmt: str, qualities, lpips=None) -> list[dict]:
  curve = []
  for q in qualities:
    bpp, dec = encode_decode(frames, fmt, int(q))
    point = {"quality": int(q), "bpp": float(np.mean(bpp)), "psnr": float(np.mean(psnr(dec, frames)))}
    if lpips is not None:
      point["lpips"] = float(np.mean(lpips(dec, frames)))
    curve.append(point)
  return sorted(curve, key=lambda p: p["bpp"])


def read_off(curve: list[dict], bpp: float, key: str = "psnr") -> dict:
  """The curve's `key` at `bpp`, linear in bpp between its points: {"value", "note"}; below
  the lowest rate: the lowest point's value with a note (the format cannot go that low)."""
  xs = np.asarray([p["bpp"] for p in curve])
  ys = np.asarray([p[key] for p in curve])
  if bpp < xs[0]:
    return {"value": None, "note": f"below the lowest rate ({xs[0]:.3f} bpp: {ys[0]:.3f})"}
  if bpp > xs[-1]:
    return {"value": None, "note": f"above the highest rate ({xs[-1]:.3f} bpp: {ys[-1]:.3f})"}
  return {"value": float(np.interp(bpp, xs, ys)), "note": ""}


def codebook_usage(codes: np.ndarray, codebook_size: int) -> list[dict]:
  """Per code position (last axis of codes): perplexity exp(H) of the used codes, the number
  of distinct codes used, the share of the codebook never used (dead), the patch count."""
  flat = np.asarray(codes).reshape(-1, codes.shape[-1])
  out = []
  for j in range(flat.shape[1]):
    counts = np.bincount(flat[:, j], minlength=codebook_size)
    p = counts[counts > 0] / counts.sum()
    used = int((counts > 0).sum())
    out.append(
      {
        "position": j,
        "perplexity": float(np.exp(-np.sum(p * np.log(p)))),
        "used": used,
        "dead_fraction": 1.0 - used / codebook_size,
        "patches": int(flat.shape[0]),
      }
    )
  return out


def frame_set(name: str, size: int, config) -> np.ndarray:
  if name == "photos":
    from data_pipeline.images.sample_photos import centre_square, sample_photos

    photos = sample_photos()
    if not photos:
      raise RuntimeError("no bundled photos (scikit-image / scikit-learn missing)")
    return np.stack([centre_square(x, size) for x in photos.values()])
  if name == "synthetic":
    from data_pipeline.tokenizer_data import load_splits

    c = config.copy_and_resolve_references()
    with c.unlocked():
      c.data.size, c.data.clips_dir, c.data.images = size, "", ""
    return load_splits(c)["heldout"][0]
  raise ValueError(f"unknown frame set {name!r} (synthetic, photos)")


def codec_point(codec, frames, lpips=None, batch: int = 8) -> dict:
  recs, codes = [], []
  for i in range(0, len(frames), batch):
    c = codec.encode(frames[i : i + batch])
    codes.append(c)
    recs.append(np.clip(codec.decode(c), 0.0, 1.0))
  rec, codes = np.concatenate(recs), np.concatenate(codes)
  cfg = codec.config
  out = {
    "bpp": cfg.n_codes * math.log2(math.prod(cfg.levels)) / (cfg.patch * cfg.patch),
    "psnr": float(np.mean(psnr(rec, frames))),
    "codebook": codebook_usage(codes, codec.codebook_size),
  }
  if lpips is not None:
    out["lpips"] = float(np.mean(lpips(rec, frames)))
  return out, rec


def save_curves(path: str, results: dict) -> None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  import matplotlib.ticker

  keys = list(results)
  metrics = ["psnr"] + (["lpips"] if "lpips" in results[keys[0]]["jpeg"][0] else [])
  fig, axes = plt.subplots(len(metrics), len(keys), figsize=(4.2 * len(keys), 3.4 * len(metrics)), squeeze=False)
  for col, key in enumerate(keys):
    r = results[key]
    for row, m in enumerate(metrics):
      ax = axes[row, col]
      for fmt, style in (("jpeg", "o-"), ("webp", "s-")):
        ax.plot([p["bpp"] for p in r[fmt]], [p[m] for p in r[fmt]], style, ms=3, label=fmt.upper())
      if "codec" in r:
        ax.plot([r["codec"]["bpp"]], [r["codec"][m]], "r*", ms=12, label="HLQ codec")
      if m == "psnr" and r["set"] == "photos":
        for name, a in ANCHORS.items():
          if r["size"] in a:
            ax.plot([a["bpp"]], [a[r["size"]]], "kx", ms=8, label=f"{name} (ImageNet, published)")
      ax.set_xscale("log")
      ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
      ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
      ax.set_xticks([0.1, 0.2, 0.5, 1, 2, 4])
      ax.set_xlabel("bits per pixel (file size, headers included)")
      ax.set_ylabel({"psnr": "PSNR (dB)", "lpips": "LPIPS (lower is better)"}[m])
      ax.set_title(f"{r['set']} {r['size']} px ({r['frames']} frames)")
      ax.grid(alpha=0.3, which="both")
      if row == 0 and (col == 0 or r["set"] == "photos"):
        ax.legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


def save_grid(path: str, rows: list[tuple[str, np.ndarray]], title: str) -> None:
  from PIL import Image, ImageDraw

  n, size = len(rows[0][1]), rows[0][1].shape[1]
  label_w = 150
  canvas = Image.new("RGB", (label_w + n * size, len(rows) * size + 24), "white")
  draw = ImageDraw.Draw(canvas)
  draw.text((4, 4), title, fill="black")
  for r, (label, frames) in enumerate(rows):
    draw.text((4, 24 + r * size + size // 2), label, fill="black")
    for i, f in enumerate(frames):
      img = Image.fromarray(np.round(np.clip(f, 0, 1) * 255).astype(np.uint8))
      canvas.paste(img, (label_w + i * size, 24 + r * size))
  canvas.save(path)


def _nearest_quality(curve, bpp):
  return min(curve, key=lambda p: abs(math.log(p["bpp"] / bpp)))["quality"]


def run(config, codec_dir, sizes, sets, jpeg_q, webp_q, use_lpips=True, out_dir=None) -> dict:
  lpips = None
  if use_lpips:
    from p3sim_jax.eval.lpips import LPIPS

    lpips = LPIPS()
  codec = None
  if codec_dir:
    from p3sim_jax.tokenizer import load_codec

    codec = load_codec(codec_dir)
    if codec.modality != "rgb":
      raise ValueError(f"{codec_dir!r} is a {codec.modality} codec, not rgb")
  results, grid = {}, None
  for name in sets:
    for size in sizes:
      frames = frame_set(name, int(size), config)
      r = {"set": name, "size": int(size), "frames": int(len(frames))}
      r["jpeg"] = format_curve(frames, "jpeg", jpeg_q, lpips)
      r["webp"] = format_curve(frames, "webp", webp_q, lpips)
      if codec is not None:
        r["codec"], rec = codec_point(codec, frames, lpips)
        for fmt in ("jpeg", "webp"):
          r[f"{fmt}_at_codec_bpp"] = {m: read_off(r[fmt], r["codec"]["bpp"], m) for m in ("psnr", "lpips") if lpips}
          if not lpips:
            r[f"{fmt}_at_codec_bpp"] = {"psnr": read_off(r[fmt], r["codec"]["bpp"])}
        if name == "photos" and (grid is None or int(size) == 256):
          k = min(6, len(frames))
          qj, qw = _nearest_quality(r["jpeg"], r["codec"]["bpp"]), _nearest_quality(r["webp"], r["codec"]["bpp"])
          grid = (
            [
              ("original", frames[:k]),
              (f"HLQ {r['codec']['bpp']:.3f} bpp", rec[:k]),
              (f"JPEG q{qj}", encode_decode(frames[:k], "jpeg", qj)[1]),
              (f"WebP q{qw}", encode_decode(frames[:k], "webp", qw)[1]),
            ],
            f"photos at {size} px: originals, the codec, JPEG and WebP at the nearest rate",
          )
      results[f"{name}_{size}"] = r
      _print(r)
  summary = {"codec": codec_dir, "anchors": ANCHORS, "results": results}
  if out_dir:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "rd.json"), "w") as f:
      json.dump(summary, f, indent=1)
    save_curves(os.path.join(out_dir, "rd_curves.png"), results)
    if grid is not None:
      save_grid(os.path.join(out_dir, "recon_grid.png"), *grid)
  return summary


def _print(r):
  print(f"{r['set']} {r['size']} px, {r['frames']} frames")
  for fmt in ("jpeg", "webp"):
    for p in r[fmt]:
      lp = f"  LPIPS {p['lpips']:.3f}" if "lpips" in p else ""
      print(f"  {fmt.upper():4s} q={p['quality']:3d}: {p['bpp']:6.3f} bpp  {p['psnr']:6.2f} dB{lp}")
  if "codec" in r:
    c = r["codec"]
    lp = f"  LPIPS {c['lpips']:.3f}" if "lpips" in c else ""
    print(f"  HLQ codec: {c['bpp']:6.3f} bpp  {c['psnr']:6.2f} dB{lp}")
    for fmt in ("jpeg", "webp"):
      at = r[f"{fmt}_at_codec_bpp"]["psnr"]
      print(f"    {fmt.upper()} at that rate: " + (f"{at['value']:.2f} dB" if at["value"] is not None else at["note"]))
    for u in c["codebook"]:
      print(
        f"    code {u['position']}: perplexity {u['perplexity']:8.1f}, {u['used']} codes used "
        f"({100 * u['dead_fraction']:.1f}% dead) over {u['patches']} patches"
      )
  if r["set"] == "photos":
    for name, a in ANCHORS.items():
      if r["size"] in a:
        print(f"  {name} (published, ImageNet, {a['bpp']:.3f} bpp): {a[r['size']]} dB")


def main(argv):
  del argv
  config = _CONFIG.value
  if config.model.modality != "rgb":
    raise ValueError(f"--config must be an RGB tokenizer config, got {config.model.modality!r}")
  summary = run(
    config,
    _CODEC.value,
    [int(s) for s in _SIZES.value],
    _SETS.value,
    [int(q) for q in _JPEG_Q.value],
    [int(q) for q in _WEBP_Q.value],
    _LPIPS.value,
    _OUT.value,
  )
  brief = {
    k: {
      "codec": {m: v for m, v in r.get("codec", {}).items() if m != "codebook"},
      **{f: r[f] for f in ("jpeg_at_codec_bpp", "webp_at_codec_bpp") if f in r},
    }
    for k, r in summary["results"].items()
  }
  print(json.dumps(brief))


if __name__ == "__main__":
  cli.run(main)
