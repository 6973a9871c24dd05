"""Teacher-forced likelihood of a known answer under a step's prompt.

`answer_nll(model, vocab, step_prompt, codes)` fills the prompt's query plan with given
target codes (e.g. the ground truth through the codecs) and returns Psi's mean negative
log-likelihood per queried value, each normalised over its own id range exactly as the
sampler draws it. Comparing the ground truth's NLL with the training loss (and with a
shuffled answer's) tells whether the prompts speak the language Psi was trained on: a
layout the model never saw gives NLLs far above its training loss.
"""

from __future__ import annotations

import jax
import numpy as np

from p3sim_jax.sequence import Vocabulary
from p3sim_jax.simulator.prompt import StepPrompt


def fill_answers(vocab: Vocabulary, sp: StepPrompt, codes: dict[str, np.ndarray]) -> np.ndarray:
  """(Q,) plan tokens with every drawn value replaced by the id of codes[m][row, col, j]."""
  q = sp.prompt.query
  tokens = q.tokens.copy()
  drawn = np.flatnonzero(tokens == -1)
  m_idx = (q.modality[drawn] - 1) // 2
  for i, m in enumerate(vocab.modalities):
    sel = drawn[m_idx == i]
    if not sel.size:
      continue
    grid = np.asarray(codes[m])
    x, y = q.positions[sel, 0], q.positions[sel, 1]
    j = q.positions[sel, 3] - vocab.np_channel_base[i] - 1
    tokens[sel] = q.value_lo[sel] + grid[y, x, j]
  return tokens


def answer_nll(
  model, vocab: Vocabulary, sp: StepPrompt, codes: dict[str, np.ndarray], *, normalize: str = "range"
) -> dict:
  """{"all", "depth", "rgb"}: mean NLL (nats) per queried value of the given answer.

  normalize: "range" (over the value's own id range, as the sampler draws) or "vocab"
  (over the whole vocabulary, as the training loss and SampleResult.logprobs).
  """
  if normalize not in ("range", "vocab"):
    raise ValueError(f"normalize must be 'range' or 'vocab', got {normalize!r}")
  ev, q = sp.prompt.evidence, sp.prompt.query
  tokens = np.concatenate([ev.tokens, fill_answers(vocab, sp, codes)]).astype(np.int32)
  positions = np.concatenate([ev.positions, q.positions]).astype(np.int32)
  modality = np.concatenate([ev.modality, q.modality]).astype(np.int32)
  logits = np.asarray(jax.jit(lambda t, p, m: model(t, p, m))(tokens[None], positions[None], modality[None]))[0]
  n_ev = len(ev.tokens)
  drawn = np.flatnonzero(q.tokens == -1)
  at = n_ev + drawn  # sequence index of each drawn value
  out, per = {}, []
  for k, i in enumerate(at):
    lo, hi = q.value_lo[drawn[k]], q.value_hi[drawn[k]]
    row = logits[i - 1] if normalize == "vocab" else logits[i - 1, lo:hi]
    row = row.astype(np.float64)
    top = row.max()
    per.append(top + np.log(np.exp(row - top).sum()) - row[tokens[i] - (0 if normalize == "vocab" else lo)])
  per = np.asarray(per)
  kinds = (q.modality[drawn] - 1) // 2
  out["all"] = float(per.mean()) if per.size else float("nan")
  for i, m in enumerate(vocab.modalities):
    if np.any(kinds == i):
      out[m] = float(per[kinds == i].mean())
  return out
