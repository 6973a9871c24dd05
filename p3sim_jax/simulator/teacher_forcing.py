"""Teacher forcing of a step prompt: Psi's likelihood of a known answer in one forward pass.

    forcer = TeacherForcer.from_sampler(simulator.sampler)      # or .from_model(psi)
    scores = forcer.score(vocab, [step_prompt, ...], [{"rgb": grid, "depth": grid}, ...])
    scores[0].nll, scores[0].correct        # per queried value, in the prompt's query order

`fill_answers` writes the given codes into the prompt's query plan (every value the
sampler would draw, in its order: the missing target depth, then every target RGB patch);
the filled sequence goes through Psi once (prompts batched, right-padded: the model is
causal, so padding never changes a real token's logits) and each value is scored against
the logits of the token before it. The NLL is normalised over the value's own id range
[value_lo, value_hi) -- the modality's V codes, exactly the choice the sampler draws from
(SampleResult.logits) -- and `nll_vocab` over the whole vocabulary (as the training loss
and SampleResult.logprobs). `correct`: the range's argmax is the given code (top-1).
Only the hidden states of the scored positions go through the head, in chunks, so a
vocabulary of 200k ids at 4096 tokens stays within a few hundred MB.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from p3sim_jax.sampling.sampler import place_params, rows_context
from p3sim_jax.sequence import Vocabulary
from p3sim_jax.simulator.prompt import StepPrompt

LOGIT_BUDGET = 1 << 24  # fp32 logits alive at once in the head (64 MB); sets the token chunk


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
    if m not in codes:
      raise ValueError(f"the prompt queries {m} values but no {m} answer was given (got {sorted(codes)})")
    grid = np.asarray(codes[m])
    n = vocab.specs[m].n_codes
    if grid.shape != (vocab.grid, vocab.grid, n) or not np.issubdtype(grid.dtype, np.integer):
      raise ValueError(f"{m} answer must be an integer ({vocab.grid}, {vocab.grid}, {n}) grid, got {grid.shape}")
    x, y = q.positions[sel, 0], q.positions[sel, 1]
    j = q.positions[sel, 3] - vocab.np_channel_base[i] - 1
    vals = grid[y, x, j]
    if vals.min() < 0 or vals.max() >= vocab.specs[m].codebook_size:
      raise ValueError(f"{m} answer codes outside [0, {vocab.specs[m].codebook_size})")
    tokens[sel] = q.value_lo[sel] + vals
  return tokens


@dataclasses.dataclass
class TokenScores:
  """Per queried value of one prompt, in the query plan's order (M values)."""

  modality: np.ndarray  # (M,) int: index into vocab.modalities
  patch: np.ndarray  # (M,) int: raster patch index (row * G + col) of the target slot
  code: np.ndarray  # (M,) int: code position within the patch
  true: np.ndarray  # (M,) int: the given code (index within the range)
  nll: np.ndarray  # (M,) float: -log p over the value's own range (the modality's V codes)
  nll_vocab: np.ndarray  # (M,) float: -log p over the whole vocabulary
  correct: np.ndarray  # (M,) bool: the range's argmax is the given code


class TeacherForcer:
  """One jitted forward + scoring function for one Psi (graphdef, params), reused across calls.

  length_bucket: the padded sequence length is a multiple of it (and of the model's attention
  chunk once longer than it), so prompts of similar size share one compiled shape.
  """

  def __init__(self, graphdef, params, *, length_bucket: int = 128, value_bucket: int = 64, mesh=None, rules=None):
    self.graphdef, self.params = graphdef, params
    self.cfg = nnx.merge(graphdef, params).cfg
    self.length_bucket, self.value_bucket = int(length_bucket), int(value_bucket)
    # mesh/rules (a sampler's): prompts split over the batch shards (data x fsdp) when their
    # number divides them, as the sampler's rows do; otherwise every device scores them all
    # (sampling.sampler.rows_context, the sampler's own rule).
    self.mesh, self.rules = mesh, None if rules is None else tuple(rules)
    if mesh is not None and self.rules is not None:
      self.params = place_params(self.cfg, params, mesh, self.rules)  # a no-op for a sampler's own
    self._fn = jax.jit(self._score_impl, static_argnames=("chunk",))

  @classmethod
  def from_model(cls, model, **kw) -> TeacherForcer:
    graphdef, _ = nnx.split(model)
    return cls(graphdef, nnx.to_pure_dict(nnx.state(model, nnx.Param)), **kw)

  @classmethod
  def from_sampler(cls, sampler, **kw) -> TeacherForcer:
    """The sampler's own model (its compute dtype and parameters): scores what it samples from."""
    kw.setdefault("mesh", sampler.mesh)
    kw.setdefault("rules", sampler.rules)
    return cls(sampler.graphdef, sampler.params, **kw)

  def _score_impl(self, params, tokens, positions, modality, at, lo, hi, target, *, chunk):
    model = nnx.merge(self.graphdef, params)
    h, _ = model.hidden(tokens, positions, modality)
    b, m = at.shape
    hg = jnp.take_along_axis(h, at[..., None], axis=1)  # (B, M, d): the state before each value
    ids = jnp.arange(self.cfg.vocab_size, dtype=jnp.int32)

    def one(args):
      hc, loc, hic, tc = args  # (B, c, d), (B, c) ...
      logits = model.logits(hc)  # (B, c, vocab) fp32
      inside = (ids >= loc[..., None]) & (ids < hic[..., None])
      ranged = jnp.where(inside, logits, -jnp.inf)
      true = jnp.take_along_axis(logits, tc[..., None], axis=-1)[..., 0]
      nll = jax.nn.logsumexp(ranged, axis=-1) - true
      nll_vocab = jax.nn.logsumexp(logits, axis=-1) - true
      return nll, nll_vocab, jnp.argmax(ranged, axis=-1) == tc

    n = m // chunk
    split = lambda a: jnp.moveaxis(a.reshape(b, n, chunk, *a.shape[2:]), 1, 0)
    outs = jax.lax.map(one, (split(hg), split(lo), split(hi), split(target)))
    return tuple(jnp.moveaxis(o, 0, 1).reshape(b, m) for o in outs)

  def _length(self, n: int) -> int:
    bucket = max(self.length_bucket, 1)
    n = -(-n // bucket) * bucket
    chunk = int(self.cfg.attention_chunk)
    if n > chunk:  # whole chunks keep the model's blockwise/chunked kernel (else it falls back to xla)
      n = -(-n // chunk) * chunk
    return n

  def score(self, vocab: Vocabulary, prompts, answers) -> list[TokenScores]:
    """Teacher-force every prompt with its answer ({modality: (G, G, n) codes}); one model call."""
    if isinstance(prompts, StepPrompt):
      prompts, answers = [prompts], [answers]
    if len(prompts) != len(answers) or not prompts:
      raise ValueError(f"need one answer per prompt, got {len(prompts)} prompts and {len(answers)} answers")
    rows = []
    for sp, ans in zip(prompts, answers):
      ev, q = sp.prompt.evidence, sp.prompt.query
      plan = fill_answers(vocab, sp, ans)
      drawn = np.flatnonzero(q.tokens == -1)
      rows.append(
        dict(
          tokens=np.concatenate([ev.tokens, plan]),
          positions=np.concatenate([ev.positions, q.positions]),
          modality=np.concatenate([ev.modality, q.modality]),
          at=len(ev.tokens) + drawn - 1,
          lo=q.value_lo[drawn],
          hi=q.value_hi[drawn],
          drawn=drawn,
          q=q,
        )
      )
    B = len(rows)
    L = self._length(max(len(r["tokens"]) for r in rows))
    M = max(len(r["at"]) for r in rows)
    chunk = 1 << max(3, min(10, int(np.log2(max(LOGIT_BUDGET // (B * self.cfg.vocab_size), 1)))))
    M = max(-(-M // self.value_bucket) * self.value_bucket, 1)
    chunk = min(chunk, 1 << int(np.ceil(np.log2(M))))
    M = -(-M // chunk) * chunk
    tok = np.zeros((B, L), np.int32)
    pos = np.zeros((B, L, 4), np.int32)
    mod = np.zeros((B, L), np.int32)
    at = np.zeros((B, M), np.int32)
    lo = np.zeros((B, M), np.int32)
    hi = np.ones((B, M), np.int32)
    tgt = np.zeros((B, M), np.int32)
    for b, r in enumerate(rows):
      n, k = len(r["tokens"]), len(r["at"])
      tok[b, :n], pos[b, :n], mod[b, :n] = r["tokens"], r["positions"], r["modality"]
      at[b, :k], lo[b, :k], hi[b, :k] = r["at"], r["lo"], r["hi"]
      tgt[b, :k] = r["tokens"][r["at"] + 1]
    with rows_context(self.mesh, self.rules, B):
      nll, nll_vocab, correct = jax.device_get(self._fn(self.params, tok, pos, mod, at, lo, hi, tgt, chunk=chunk))
    out = []
    for b, r in enumerate(rows):
      k, q, drawn = len(r["at"]), r["q"], r["drawn"]
      mi = (q.modality[drawn] - 1) // 2
      out.append(
        TokenScores(
          modality=mi.astype(np.int32),
          patch=(q.positions[drawn, 1] * vocab.grid + q.positions[drawn, 0]).astype(np.int32),
          code=(q.positions[drawn, 3] - vocab.np_channel_base[mi] - 1).astype(np.int32),
          true=(tgt[b, :k] - lo[b, :k]).astype(np.int32),
          nll=np.asarray(nll[b, :k], np.float64),
          nll_vocab=np.asarray(nll_vocab[b, :k], np.float64),
          correct=np.asarray(correct[b, :k], bool),
        )
      )
    return out


def answer_nll(
  model, vocab: Vocabulary, sp: StepPrompt, codes: dict[str, np.ndarray], *, normalize: str = "range"
) -> dict:
  """{"all", "depth", "rgb"}: mean NLL (nats) per queried value of the given answer.

  normalize: "range" (over the value's own id range, as the sampler draws) or "vocab"
  (over the whole vocabulary, as the training loss and SampleResult.logprobs). For many
  prompts, build one TeacherForcer and call `score` (this compiles per call's shape).
  """
  if normalize not in ("range", "vocab"):
    raise ValueError(f"normalize must be 'range' or 'vocab', got {normalize!r}")
  s = TeacherForcer.from_model(model).score(vocab, [sp], [codes])[0]
  per = s.nll if normalize == "range" else s.nll_vocab
  out = {"all": float(per.mean()) if per.size else float("nan")}
  for i, m in enumerate(vocab.modalities):
    if np.any(s.modality == i):
      out[m] = float(per[s.modality == i].mean())
  return out
