"""Metrics: metrics.jsonl (one object per logged step), TensorBoard event files
(tensorboardX), a progress log line with rate and ETA, and loss_curve.png at the end.

Psi's pretraining and the tokenizer's training both write through it. The tokenizer names its
loss "loss/total" (`loss_key`), also writes held-out rows (`progress=False`: no progress line)
and draws its own curves.png from `rows()` instead of loss_curve.png (`loss_curve=False`).

The workdir may be local or a bucket (gs://...; etils.epath, which orbax already uses). Object
stores cannot append, so metrics.jsonl is kept in memory and rewritten whole on a remote
workdir (it is small: one line per logged step); a local one is appended to."""

from __future__ import annotations

import json
import logging
import math
import os
import time

import numpy as np
from etils import epath


def is_remote(path: str) -> bool:
  return "://" in str(path)


class MetricsWriter:
  def __init__(
    self,
    workdir: str,
    *,
    total_steps: int,
    start_step: int = 0,
    enabled: bool = True,
    loss_key: str = "loss",
    loss_curve: bool = True,
  ):
    self.workdir, self.total, self.enabled = workdir, int(total_steps), enabled
    self.loss_key, self.loss_curve = loss_key, loss_curve
    self.path = epath.Path(workdir) / "metrics.jsonl"
    self._t0, self._s0 = time.time(), start_step
    self._tb = None
    self._lines: list[str] = []
    if enabled:
      epath.Path(workdir).mkdir(parents=True, exist_ok=True)
      self._lines = self._lines_up_to(start_step) if start_step > 0 else []
      self.path.write_text("".join(self._lines))
      from tensorboardX import SummaryWriter

      self._tb = SummaryWriter(os.path.join(workdir, "tensorboard"))

  def _lines_up_to(self, step: int) -> list[str]:
    """On resume, the lines logged up to the checkpoint (later ones will be logged again)."""
    if not self.path.exists():
      return []
    return [l + "\n" for l in self.path.read_text().splitlines() if l.strip() and json.loads(l)["step"] <= step]

  def rows(self) -> list[dict]:
    """Every row of this run so far (those kept from before a resume included)."""
    return [json.loads(l) for l in self._lines]

  def write(self, step: int, scalars: dict, *, progress: bool = True) -> None:
    """One row at `step`; progress=False leaves out the progress log line (an evaluation row)."""
    if not self.enabled:
      return
    row = {"step": int(step)}
    row.update(
      {k: (float(v) if isinstance(v, (int, float, np.floating, np.integer)) else v) for k, v in scalars.items()}
    )
    line = json.dumps(row) + "\n"
    self._lines.append(line)
    if is_remote(self.workdir):
      self.path.write_text("".join(self._lines))
    else:
      with open(self.path, "a") as f:
        f.write(line)
    for k, v in row.items():
      if k != "step" and isinstance(v, float) and math.isfinite(v):
        self._tb.add_scalar(k, v, step)
    if not progress:
      return
    done = step - self._s0
    rate = done / max(time.time() - self._t0, 1e-9)
    eta = (self.total - step) / rate if rate > 0 else float("inf")
    extra = "".join(
      f" {k}={row[k]:.4g}" for k in ("lr", "grad_norm", "tokens_per_s", "mfu") if k in row and isinstance(row[k], float)
    )
    logging.info(
      "step %d/%d %s=%.4f%s | %.2f steps/s, ETA %s",
      step,
      self.total,
      self.loss_key,
      row.get(self.loss_key, float("nan")),
      extra,
      rate,
      _fmt_eta(eta),
    )

  def close(self) -> str | None:
    if not self.enabled:
      return None
    self._tb.flush()
    self._tb.close()
    if not self.loss_curve:
      return None
    return plot_loss_curve(str(self.path), str(epath.Path(self.workdir) / "loss_curve.png"))


def _fmt_eta(s: float) -> str:
  if not math.isfinite(s):
    return "?"
  return time.strftime("%H:%M:%S", time.gmtime(s)) if s < 86400 else f"{s / 86400:.1f}d"


def plot_loss_curve(jsonl: str, png: str) -> str | None:
  import matplotlib

  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  jsonl, png_path = epath.Path(jsonl), epath.Path(png)
  if not jsonl.exists():
    return None
  rows = [json.loads(l) for l in jsonl.read_text().splitlines() if l.strip()]
  if not rows:
    return None
  steps = [r["step"] for r in rows]
  fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
  ax.plot(steps, [r["loss"] for r in rows], label="loss (value tokens)")
  for k in sorted(k for k in rows[-1] if k.startswith("loss/")):
    ax.plot(steps, [r.get(k, np.nan) for r in rows], label=k, alpha=0.7)
  held = [(r["step"], r["heldout/loss"]) for r in rows if "heldout/loss" in r]
  if held:  # clips never trained on: the gap to the training loss is memorisation
    ax.plot(*zip(*held), "k--o", ms=3, label="held-out loss")
  ax.set_xlabel("step"), ax.set_ylabel("cross entropy (nats)"), ax.legend(), ax.grid(alpha=0.3)
  ax.set_title("Psi pretraining loss")
  if "lr" in rows[-1]:
    ax2.plot(steps, [r["lr"] for r in rows], color="tab:orange")
    ax2.set_xlabel("step"), ax2.set_ylabel("learning rate"), ax2.grid(alpha=0.3)
    ax2.set_title("WSD schedule")
  fig.tight_layout()
  with png_path.open("wb") as f:
    fig.savefig(f, format="png", dpi=110)
  plt.close(fig)
  return png
