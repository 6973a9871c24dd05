"""The constrained token allocator: patch counts per (modality, frame) that fill L exactly.

Segment i costs c_i tokens per kept patch (1 pointer + n_codes values) and keeps k_i
patches within hard caps lo_i <= k_i <= hi_i. We need sum_i c_i k_i == L exactly: no
padding, no truncated patch. With costs 5 (rgb) and 3 (depth, flow) not every L is
reachable from every structure (an RGB-only sequence can never have 4096 tokens, 4096 is
not a multiple of 5), so feasibility is decided exactly, by the set of sums each suffix
of segments can reach (a bitset per suffix, computed once per structure and cached).

Sampling: draw a target k_i uniformly within the caps, rescale the targets toward the
caps so their total is L, then round segment by segment to the nearest count that keeps
the rest of the sequence able to reach the remaining budget exactly.
"""

from __future__ import annotations

import functools

import numpy as np


class InfeasibleError(ValueError):
  """No patch counts within the caps fill the sequence length exactly."""


@functools.lru_cache(maxsize=512)
def suffix_reach(costs: tuple[int, ...], lo: tuple[int, ...], hi: tuple[int, ...], length: int) -> np.ndarray:
  """reach[i, s]: segments i..n-1 can sum to exactly s tokens (s in [0, length])."""
  n = len(costs)
  reach = np.zeros((n + 1, length + 1), bool)
  reach[n, 0] = True
  for i in range(n - 1, -1, -1):
    c, a, b = costs[i], lo[i], hi[i]
    if a > b:
      continue  # empty caps: nothing reachable
    mask = np.zeros(c * b + 1, np.int32)
    mask[c * a :: c] = 1
    conv = np.convolve(reach[i + 1].astype(np.int32), mask)[: length + 1]
    reach[i] = conv > 0
  reach.setflags(write=False)
  return reach


def is_feasible(costs, lo, hi, length: int) -> bool:
  return bool(suffix_reach(tuple(costs), tuple(lo), tuple(hi), int(length))[0, length])


def allocate(rng: np.random.Generator, costs, lo, hi, length: int) -> np.ndarray:
  """Patch counts k (n,) with lo <= k <= hi and sum(costs * k) == length exactly."""
  costs_t, lo_t, hi_t = tuple(int(c) for c in costs), tuple(int(v) for v in lo), tuple(int(v) for v in hi)
  reach = suffix_reach(costs_t, lo_t, hi_t, int(length))
  if not reach[0, length]:
    raise InfeasibleError(
      f"no patch counts fill {length} tokens exactly: costs {costs_t}, caps "
      f"{list(zip(lo_t, hi_t))} (max {sum(c * h for c, h in zip(costs_t, hi_t))} tokens)"
    )
  # Small n (<= ~13 segments): plain Python floats beat NumPy's per-call overhead here.
  n = len(costs_t)
  r = rng.random(n).tolist()
  u = [a + ri * (b - a) for a, b, ri in zip(lo_t, hi_t, r)]
  total = sum(c * x for c, x in zip(costs_t, u))
  low = sum(c * a for c, a in zip(costs_t, lo_t))
  high = sum(c * b for c, b in zip(costs_t, hi_t))
  if total > length:
    f = (length - low) / max(total - low, 1e-9)
    u = [a + (x - a) * f for a, x in zip(lo_t, u)]
  else:
    f = (length - total) / max(high - total, 1e-9)
    u = [x + (b - x) * f for b, x in zip(hi_t, u)]
  k = np.empty(n, np.int64)
  remaining = int(length)
  for i in range(n):
    ci, a_i, b_i, nxt = costs_t[i], lo_t[i], hi_t[i], reach[i + 1]
    # Nearest feasible count to the target, searching outward (usually 0-2 steps).
    k0 = min(max(int(round(u[i])), a_i), b_i)
    for d in range(0, b_i - a_i + 1):
      hit = None
      for kk in (k0 - d, k0 + d) if d else (k0,):
        if a_i <= kk <= b_i:
          r = remaining - ci * kk
          if 0 <= r <= length and nxt[r]:
            hit = kk
            break
      if hit is not None:
        break
    k[i] = hit
    remaining -= ci * hit
  assert remaining == 0
  return k
