"""The copy prior: a non-learned predictor of the target frame's codes, the reference that
says whether Psi uses the flow it is given.

Definition (the one place it is written down; docs and diagnostics refer here):

Inputs: the source frame's code grid S (G, G, n) of one modality (RGB or depth: any grid
of patch codes), Gamma's pixel flow F (H, W, 2) from source to target with its validity
(H, W) (docs/design.md §3: forward flow, channel 0 = dx, 1 = dy, target = source + flow), and
the patch size p (H = W = G * p).

1. Carry. Every source pixel (i, j) with valid flow lands at the target pixel
   (round(i + dy), round(j + dx)), rounded to the nearest pixel (halves up:
   floor(x + 0.5)); landings outside the image are dropped. The landing pixel lies in
   target patch q, the source pixel in source patch s (raster patch indices, row * G + col).
2. Choose. For each target patch q, the source patch that contributes the most such
   landings (ties: the lowest patch index) is its *carried* source; if no valid pixel lands
   in q, the fallback is the same-position source patch s = q (copying the source frame).
3. Predict. The predicted code of (q, code position j) is c_hat = S[source(q), j].
4. Distribute. Over the V values of a code position, the prior puts mass 1 - eps on c_hat
   and eps / V on every value (c_hat included):
       p(c) = (1 - eps) [c == c_hat] + eps / V.
   eps is the maximum-likelihood value on the set of tokens being scored: with acc the
   top-1 accuracy of c_hat on that set, eps = (1 - acc) V / (V - 1), capped at 1 (uniform)
   when acc < 1 / V. The mean NLL of the set is then
       -[acc log acc + (1 - acc) log((1 - acc) / (V - 1))]   (nats; 0 log 0 = 0),
   which is log V at chance and 0 when every code is copied right: no member of this
   family scores the set better, so the comparison is the strongest a copy can make.

Because eps is fit on the scored set, the NLL of a union of sets is not the mean of the
sets' NLLs: tally correct copies and tokens, then call `fit_eps` once on the totals.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CopyPrediction:
  """Which source patch the copy prior takes for every target patch, and its codes."""

  source_patch: np.ndarray  # (G, G) int: raster index of the source patch copied into each target patch
  carried: np.ndarray  # (G, G) bool: True where flow carried it, False where it fell back to the same patch
  votes: np.ndarray  # (G, G) int: valid source pixels of `source_patch` landing in the target patch
  codes: np.ndarray | None = None  # (G, G, n) int: the predicted codes (None if no grid was given)


def _check_flow(flow: np.ndarray, flow_valid: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray, int]:
  flow = np.asarray(flow)
  flow_valid = np.asarray(flow_valid)
  if flow.ndim != 3 or flow.shape[-1] != 2:
    raise ValueError(f"flow must be (H, W, 2), got {flow.shape}")
  H, W = flow.shape[:2]
  if flow_valid.shape != (H, W) or flow_valid.dtype != bool:
    raise ValueError(f"flow_valid must be a bool ({H}, {W}) mask, got {flow_valid.dtype} {flow_valid.shape}")
  if H != W or patch < 1 or H % patch:
    raise ValueError(f"the copy prior needs a square image that is a multiple of the patch {patch}, got {H}x{W}")
  if not np.all(np.isfinite(flow[flow_valid])):
    raise ValueError("flow is not finite where flow_valid is True")
  return flow.astype(np.float64), flow_valid, H // patch


def carry_sources(flow: np.ndarray, flow_valid: np.ndarray, patch: int) -> CopyPrediction:
  """Steps 1-2 of the module docstring: the source patch copied into every target patch."""
  flow, valid, g = _check_flow(flow, flow_valid, patch)
  H = flow.shape[0]
  ii, jj = np.nonzero(valid)
  ti = np.floor(ii + flow[ii, jj, 1] + 0.5).astype(np.int64)
  tj = np.floor(jj + flow[ii, jj, 0] + 0.5).astype(np.int64)
  inside = (ti >= 0) & (ti < H) & (tj >= 0) & (tj < H)
  ii, jj, ti, tj = ii[inside], jj[inside], ti[inside], tj[inside]
  p = g * g
  src = (ii // patch) * g + jj // patch
  tgt = (ti // patch) * g + tj // patch
  votes = np.bincount(tgt * p + src, minlength=p * p).reshape(p, p)  # [target patch, source patch]
  best = np.argmax(votes, axis=1)  # first maximum: ties go to the lowest source patch index
  most = votes[np.arange(p), best]
  carried = most > 0
  source_patch = np.where(carried, best, np.arange(p))
  return CopyPrediction(source_patch.reshape(g, g), carried.reshape(g, g), most.reshape(g, g))


def copy_prior(source_codes: np.ndarray, flow: np.ndarray, flow_valid: np.ndarray, patch: int) -> CopyPrediction:
  """Steps 1-3: the carried sources and the predicted code grid (G, G, n) of one modality."""
  sources = carry_sources(flow, flow_valid, patch)
  g = sources.source_patch.shape[0]
  codes = np.asarray(source_codes)
  if codes.ndim != 3 or codes.shape[:2] != (g, g) or not np.issubdtype(codes.dtype, np.integer):
    raise ValueError(f"source_codes must be an integer ({g}, {g}, n_codes) grid, got {codes.dtype} {codes.shape}")
  flat = codes.reshape(g * g, -1)
  return dataclasses.replace(sources, codes=flat[sources.source_patch.ravel()].reshape(codes.shape))


def fit_eps(correct: int, total: int, codebook_size: int) -> dict:
  """Step 4 on a set of `total` tokens of which `correct` were copied right.

  Returns {"acc", "eps", "nll"} (nll: mean nats per token under the maximum-likelihood eps;
  NaN for an empty set).
  """
  V = int(codebook_size)
  if V < 2:
    raise ValueError(f"codebook_size must be >= 2, got {V}")
  if total < 0 or not 0 <= correct <= total:
    raise ValueError(f"need 0 <= correct <= total, got {correct} of {total}")
  if total == 0:
    return {"acc": float("nan"), "eps": float("nan"), "nll": float("nan")}
  acc = correct / total
  if acc <= 1.0 / V:  # the optimum leaves the family's range: uniform
    return {"acc": acc, "eps": 1.0, "nll": float(np.log(V))}
  eps = (1.0 - acc) * V / (V - 1)
  nll = -acc * np.log(acc)
  if acc < 1.0:
    nll -= (1.0 - acc) * np.log((1.0 - acc) / (V - 1))
  return {"acc": acc, "eps": float(eps), "nll": max(float(nll), 0.0) + 0.0}  # + 0.0: no -0.0 for a perfect copy


def log_prob(predicted: np.ndarray, true: np.ndarray, eps: float, codebook_size: int) -> np.ndarray:
  """Per-token log p(true) under the prior with a given eps (the definition, step 4)."""
  V = int(codebook_size)
  hit = np.asarray(predicted) == np.asarray(true)
  with np.errstate(divide="ignore"):
    return np.where(hit, np.log(1.0 - eps + eps / V), np.log(eps / V))
