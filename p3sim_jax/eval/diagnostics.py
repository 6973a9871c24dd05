"""Does Psi use its conditioning? Teacher-forced scores of step prompts against references.

    forcer = TeacherForcer.from_sampler(sim.sampler)
    prep = sim.prepare(source, target_pose, motions, key=k)       # the prompt `sim.step` samples
    [d] = diagnose_steps(forcer, sim.vocab, sim.codecs, [StepInput.from_prepared(prep, rgb1, depth1, covisible)])
    tally = Tally(sim.vocab); tally.add(d); tally.table()          # {modality: {split: row}}

For one step prompt laid out exactly as the simulator builds it (Simulator.prepare /
prompt.step_prompt), the TRUE target codes (the ground-truth target frame through the
codecs) are appended in the prompt's own query order -- the target depth queries, then
every target RGB patch -- and Psi scores them in one forward pass
(p3sim_jax.simulator.teacher_forcing). Per queried value token:
  model NLL   -log p(true code), normalised over the modality's V code values (the
              value's id range, exactly the choice the sampler draws from); nats.
  model acc   the argmax over those V values is the true code.
Beside it, on the same tokens:
  chance      log V (acc 1 / V).
  copy        the copy prior (p3sim_jax.eval.copy_prior: the codes of the source patch that
              Gamma's flow carries to the target patch, eps fit by maximum likelihood on
              the scored set); `carried` is the share of tokens whose patch the flow
              carried (the rest copy the same-position source patch).
  codec       the share of true codes the codec reproduces, encode(decode(c)) == c: how
              stable the target itself is under the tokenizer.
Splits (by target patch; a token belongs to its patch's splits):
  all          every scored token.
  covisible    the majority (> 1/2) of the patch's pixels is covisible with the source
               (exact ground truth, p3sim_jax.eval.synthetic.covisibility);
  disoccluded  the others (covisible and disoccluded partition `all` when covisibility is
               known; without it, neither appears);
  gamma_empty  patches where Gamma gave no target-depth evidence (not in the prompt's
               sparse depth); overlaps covisible and disoccluded. Depth is queried only on
               these patches, so for depth gamma_empty == all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from p3sim_jax.eval.copy_prior import copy_prior, fit_eps
from p3sim_jax.sequence import Vocabulary, parse

SPLITS = ("all", "covisible", "disoccluded", "gamma_empty")
COLUMNS = (
  "tokens",
  "model_nll",
  "model_acc",
  "copy_nll",
  "copy_acc",
  "chance_nll",
  "codec_reproduce",
  "copy_eps",
  "carried",
)


def patch_majority(mask: np.ndarray, patch: int) -> np.ndarray:
  """(H, W) bool -> (H/p, W/p) bool: more than half of the patch's pixels are True."""
  mask = np.asarray(mask, bool)
  H, W = mask.shape
  if H % patch or W % patch:
    raise ValueError(f"a {H}x{W} mask is not a whole number of {patch}-pixel patches")
  frac = mask.reshape(H // patch, patch, W // patch, patch).mean(axis=(1, 3))
  return frac > 0.5


@dataclasses.dataclass
class StepInput:
  """One step prompt and the truth to score it with.

  target_depth None: the true depth is unknown; `depth_fill` codes (e.g. the sampled ones)
  then stand in for the target-depth queries, so the RGB values are scored after the same
  sequence, and depth is not scored. covisible None: no covisible / disoccluded split.
  """

  prompt: object  # p3sim_jax.simulator.prompt.StepPrompt
  conditioning: object  # geometry.Conditioning of the step (flow, flow_valid on the source grid)
  target_rgb: np.ndarray  # (H, W, 3) in [0, 1]
  target_depth: np.ndarray | None = None  # (H, W) z-depth
  covisible: np.ndarray | None = None  # (H, W) bool, ground truth
  depth_fill: np.ndarray | None = None  # (G, G, n_depth) codes used when target_depth is None
  name: str = ""

  @classmethod
  def from_prepared(cls, prep, target_rgb, target_depth=None, covisible=None, **kw) -> StepInput:
    """From Simulator.prepare's PreparedStep (or a StepResult: same .prompt, .conditioning)."""
    return cls(prep.prompt, prep.conditioning, target_rgb, target_depth, covisible, **kw)


@dataclasses.dataclass
class StepDiagnostics:
  """Per scored token of one step (M tokens), plus the step's patch masks."""

  name: str
  modality: np.ndarray  # (M,) int: index into vocab.modalities
  patch: np.ndarray  # (M,) raster patch index
  nll: np.ndarray  # (M,) model NLL over the modality's V codes (nats)
  correct: np.ndarray  # (M,) model top-1
  copy_correct: np.ndarray  # (M,) the copy prior's code is the true one
  carried: np.ndarray  # (M,) the copy prior's patch was carried by flow (not a fallback)
  codec_reproduce: np.ndarray  # (M,) encode(decode(true)) reproduces the true code
  splits: dict  # {split: (M,) bool}
  patch_splits: dict  # {split: (G, G) bool}


def _encode(codec, x: np.ndarray) -> np.ndarray:
  return np.asarray(codec.encode(np.asarray(x, np.float32)), np.int32)


def _reproduced(codec, codes: np.ndarray) -> np.ndarray:
  """(G, G, n) codes -> (G, G, n) bool: encode(decode(codes)) == codes."""
  again = _encode(codec, np.asarray(codec.decode(np.asarray(codes, np.int32)[None]), np.float32))[0]
  return again == codes


def diagnose_steps(forcer, vocab: Vocabulary, codecs: Mapping, steps: Sequence[StepInput]) -> list[StepDiagnostics]:
  """Teacher-force every step with its truth (one batched forward pass) and score the references."""
  if not steps:
    return []
  g, p = vocab.grid, vocab.patch_size
  answers, prepared = [], []
  for s in steps:
    rgb = np.asarray(s.target_rgb, np.float32)
    if rgb.shape != (vocab.image_size, vocab.image_size, 3):
      raise ValueError(f"step {s.name!r}: target_rgb must be {(vocab.image_size,) * 2 + (3,)}, got {rgb.shape}")
    true = {"rgb": _encode(codecs["rgb"], rgb[None])[0]}
    scored = {"rgb"}
    if s.target_depth is not None:
      depth = np.asarray(s.target_depth, np.float32)
      if depth.shape != rgb.shape[:2]:
        raise ValueError(f"step {s.name!r}: target_depth must be {rgb.shape[:2]}, got {depth.shape}")
      true["depth"] = _encode(codecs["depth"], depth[None, ..., None])[0]
      scored.add("depth")
    elif s.prompt.counts["depth_query"]:
      if s.depth_fill is None:
        raise ValueError(f"step {s.name!r}: the prompt queries target depth; give target_depth or depth_fill")
      true["depth"] = np.asarray(s.depth_fill, np.int32)
    answers.append(true)
    prepared.append(scored)
  scores = forcer.score(vocab, [s.prompt for s in steps], answers)

  out = []
  for s, true, scored, sc in zip(steps, answers, prepared, scores):
    sp, cond = s.prompt, s.conditioning
    context = parse(vocab, sp.prompt.evidence.tokens).codes
    masks = {"all": np.ones((g, g), bool), "gamma_empty": ~np.asarray(sp.depth_evidence, bool)}
    if s.covisible is not None:
      cov = patch_majority(s.covisible, p)
      masks["covisible"], masks["disoccluded"] = cov, ~cov
    copy_ok = np.zeros(len(sc.nll), bool)
    carried = np.zeros(len(sc.nll), bool)
    codec_ok = np.zeros(len(sc.nll), bool)
    keep = np.zeros(len(sc.nll), bool)
    for m in scored:
      sel = sc.modality == vocab.modality_index[m]
      if not sel.any():
        continue
      keep |= sel
      src = context.get((m, sp.layout.context))
      if src is None or np.any(src < 0):
        raise ValueError(f"step {s.name!r}: the prompt has no complete {m} source frame in slot {sp.layout.context}")
      cp = copy_prior(src, cond.flow, cond.flow_valid, p)
      rows, cols = sc.patch[sel] // g, sc.patch[sel] % g
      copy_ok[sel] = cp.codes[rows, cols, sc.code[sel]] == sc.true[sel]
      carried[sel] = cp.carried[rows, cols]
      codec_ok[sel] = _reproduced(codecs[m], true[m])[rows, cols, sc.code[sel]]
    rows, cols = sc.patch[keep] // g, sc.patch[keep] % g
    out.append(
      StepDiagnostics(
        name=s.name,
        modality=sc.modality[keep],
        patch=sc.patch[keep],
        nll=sc.nll[keep],
        correct=sc.correct[keep],
        copy_correct=copy_ok[keep],
        carried=carried[keep],
        codec_reproduce=codec_ok[keep],
        splits={k: v[rows, cols] for k, v in masks.items()},
        patch_splits=masks,
      )
    )
  return out


class Tally:
  """Sums over tokens per (group, modality, split); `table()` gives the rows (see COLUMNS).

  Pooled, not averaged per step: the copy prior's eps is fit once on each row's tokens.
  """

  def __init__(self, vocab: Vocabulary):
    self.vocab = vocab
    self.sums: dict[tuple[str, str, str], np.ndarray] = {}  # tokens, nll, correct, copy, codec, carried

  def add(self, d: StepDiagnostics, group: str = "all") -> None:
    for mi, m in enumerate(self.vocab.modalities):
      sel_m = d.modality == mi
      if not sel_m.any():
        continue
      for split, mask in d.splits.items():
        sel = sel_m & mask
        row = np.array(
          [
            sel.sum(),
            d.nll[sel].sum(),
            d.correct[sel].sum(),
            d.copy_correct[sel].sum(),
            d.codec_reproduce[sel].sum(),
            d.carried[sel].sum(),
          ],
          np.float64,
        )
        key = (group, m, split)
        self.sums[key] = self.sums.get(key, 0) + row

  def groups(self) -> list[str]:
    return sorted({k[0] for k in self.sums})

  def table(self, group: str = "all") -> dict:
    """{modality: {split: {column: value}}} for one group (empty splits omitted)."""
    out: dict = {}
    for m in self.vocab.modalities:
      V = self.vocab.specs[m].codebook_size
      for split in SPLITS:
        s = self.sums.get((group, m, split))
        if s is None or s[0] == 0:
          continue
        n = int(s[0])
        fit = fit_eps(int(s[3]), n, V)
        out.setdefault(m, {})[split] = dict(
          tokens=n,
          model_nll=float(s[1] / n),
          model_acc=float(s[2] / n),
          copy_nll=fit["nll"],
          copy_acc=fit["acc"],
          chance_nll=float(np.log(V)),
          codec_reproduce=float(s[4] / n),
          copy_eps=fit["eps"],
          carried=float(s[5] / n),
        )
    return out


def step_table(vocab: Vocabulary, d: StepDiagnostics) -> dict:
  """The table of one step alone (what rollout steps and evaluation items record)."""
  t = Tally(vocab)
  t.add(d)
  return t.table()


def flat_metrics(table: dict) -> dict[str, float]:
  """A few scalars of a step's table for per-item metrics (averaged by the evaluation runner):
  tf_<m>_nll / tf_<m>_acc (model), copy_<m>_nll / copy_<m>_acc, and the RGB splits' NLLs."""
  out = {}
  for m, rows in table.items():
    r = rows["all"]
    out.update({f"tf_{m}_nll": r["model_nll"], f"tf_{m}_acc": r["model_acc"]})
    out.update({f"copy_{m}_nll": r["copy_nll"], f"copy_{m}_acc": r["copy_acc"]})
    if m == "rgb":
      for split in ("covisible", "disoccluded", "gamma_empty"):
        if split in rows:
          out[f"tf_rgb_{split}_nll"] = rows[split]["model_nll"]
          out[f"copy_rgb_{split}_nll"] = rows[split]["copy_nll"]
  return out


HEADER = ("modality", "split", "tokens", "model NLL", "model acc", "copy NLL", "copy acc", "chance NLL", "codec rep.")


def format_table(table: dict, title: str = "") -> str:
  """The table as aligned text (NLL in nats per value token, accuracies as fractions)."""
  lines = [title] if title else []
  rows = [HEADER]
  for m, splits in table.items():
    for split, r in splits.items():
      rows.append(
        (
          m,
          split,
          str(r["tokens"]),
          f"{r['model_nll']:.3f}",
          f"{r['model_acc']:.3f}",
          f"{r['copy_nll']:.3f}",
          f"{r['copy_acc']:.3f}",
          f"{r['chance_nll']:.3f}",
          f"{r['codec_reproduce']:.3f}",
        )
      )
  widths = [max(len(r[i]) for r in rows) for i in range(len(HEADER))]
  for k, r in enumerate(rows):
    lines.append("  ".join(c.rjust(w) if i >= 2 else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
    if k == 0:
      lines.append("  ".join("-" * w for w in widths))
  return "\n".join(lines)
