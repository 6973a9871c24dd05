"""How a step turns Psi's draws of the target RGB into pixels (SimulatorConfig.rgb_readout).

"sample" (the paper): the codec decodes the codes Psi drew, evidence codes where the prompt
gave them. "mean" (beyond the paper): each queried code position is decoded from its
expected FSQ latent under Psi's predicted distribution,

    z(patch, code) = sum_k p(k | prompt, the values drawn before it) * codebook[k],

and evidence positions from their own code's latent. Where Psi is sure (one code has all
the mass) the two agree; where it is not (disoccluded space, an object of unknown motion,
a model trained briefly) a drawn code commits to one of many textures, and PSNR pays for
every wrong commitment, while the expected latent is the minimum squared-error estimate of
the latent (given the drawn prefix: the conditioning of later values is still the sampled
sequence). The decoder is one network on the continuous FSQ box, so a point between code
book entries decodes like any other. docs/evaluation.md "Target RGB from the geometry"
scores both.
"""

from __future__ import annotations

import numpy as np

from p3sim_jax.sampling import SampleResult
from p3sim_jax.sampling.plan import SAMPLE
from p3sim_jax.sequence import Prompt, Vocabulary


def drawn_cells(vocab: Vocabulary, prompt: Prompt, modality: str, slot: int):
  """Where the prompt's drawn values of (modality, slot) go: (draw index j into
  SampleResult.values / logits, patch row y, patch column x, code position c), each (Q,)."""
  q = prompt.query
  drawn = q.tokens == SAMPLE
  draw_index = np.cumsum(drawn) - 1
  m = vocab.modalities.index(modality)
  sel = drawn & (q.modality == 2 + 2 * m) & (q.positions[:, 2] == slot)
  code = q.positions[sel, 3] - vocab.np_channel_base[m] - 1
  return draw_index[sel], q.positions[sel, 1], q.positions[sel, 0], code


def code_probabilities(result: SampleResult, row: int, draws: np.ndarray, lo: np.ndarray, size: int) -> np.ndarray:
  """(Q, size) float64 softmax of Psi's unfiltered logits over each drawn value's code range."""
  if result.logits is None:
    raise ValueError("the mean readout needs the sampler's logits (Sampler.sample(..., return_logits=True))")
  cols = (lo - result.logit_starts[row, draws])[:, None] + np.arange(size)[None, :]
  logits = np.take_along_axis(result.logits[row, draws].astype(np.float64), cols, axis=1)
  logits -= logits.max(axis=1, keepdims=True)
  p = np.exp(logits)
  return p / p.sum(axis=1, keepdims=True)


def mean_latents(
  vocab: Vocabulary,
  prompt: Prompt,
  result: SampleResult,
  grids: np.ndarray,
  codebook: np.ndarray,
  modality: str,
  slot: int,
) -> np.ndarray:
  """(R, G, G, n_codes, d) float32 latents of one prompt's rows: the code book entry of every
  code of `grids` (R, G, G, n_codes >= 0: result.code_grid of (modality, slot), evidence and
  drawn, absent patches as the caller fills them), replaced at each drawn position by its
  expected latent."""
  if np.any(grids < 0):
    raise ValueError(f"the mean readout needs a code at every {modality} position of slot {slot}")
  latents = codebook[grids]
  draws, y, x, c = drawn_cells(vocab, prompt, modality, slot)
  if draws.size:
    lo = prompt.query.value_lo[prompt.query.tokens == SAMPLE][draws]
    for r in range(len(grids)):
      p = code_probabilities(result, r, draws, lo, codebook.shape[0])
      latents[r, y, x, c] = (p @ codebook.astype(np.float64)).astype(np.float32)
  return latents
