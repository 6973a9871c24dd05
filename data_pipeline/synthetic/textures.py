"""Procedural textures: 2D images for the room, 3D colour fields for objects.

RGB must have structure for the tokenizers and the world model to learn anything,
so every surface gets a pattern: checker, value noise, stripes or a gradient. Object
patterns are evaluated at mesh vertices in the object's own frame, so they move
rigidly with the object (flow is then meaningful on object interiors).
"""

from __future__ import annotations

import numpy as np

PATTERNS = ("checker", "noise", "stripes", "gradient")


def random_colour(rng: np.random.Generator) -> np.ndarray:
  """A saturated-enough RGB colour in [0, 1] (HSV sampling keeps colours distinct)."""
  h, s, v = rng.uniform(0, 1), rng.uniform(0.35, 0.95), rng.uniform(0.35, 1.0)
  i = int(h * 6) % 6
  f = h * 6 - int(h * 6)
  p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
  return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def _value_noise(rng: np.random.Generator, coords: np.ndarray, octaves: int = 3) -> np.ndarray:
  """Smooth noise in [0, 1] at `coords` (N, D): trilinear interpolation of random lattices."""
  d = coords.shape[1]
  out = np.zeros(len(coords))
  amp_total = 0.0
  for o in range(octaves):
    res = 4 * 2**o
    lattice = rng.uniform(0, 1, size=(res + 1,) * d)
    x = np.mod(coords, 1.0) * res
    i0 = np.minimum(np.floor(x).astype(int), res - 1)  # np.mod(-tiny, 1) == 1.0
    f = x - i0
    f = f * f * (3 - 2 * f)  # smoothstep: no visible lattice seams
    acc = np.zeros(len(coords))
    for corner in range(2**d):
      offs = np.array([(corner >> k) & 1 for k in range(d)])
      w = np.prod(np.where(offs, f, 1 - f), axis=1)
      acc += w * lattice[tuple((i0 + offs).T)]
    amp = 0.5**o
    out += amp * acc
    amp_total += amp
  return out / amp_total


def check_patterns(patterns) -> tuple[str, ...]:
  patterns = tuple(patterns)
  unknown = [p for p in patterns if p not in PATTERNS]
  if not patterns or unknown:
    raise ValueError(f"patterns must be a non-empty subset of {PATTERNS}, got {patterns}")
  return patterns


def pattern_field(
  rng: np.random.Generator, coords: np.ndarray, pattern: str | None = None, choices: tuple[str, ...] = PATTERNS
) -> np.ndarray:
  """Colours (N, 3) in [0, 1] of a pattern evaluated at `coords` (N, 2 or 3): `pattern`, or one
  drawn uniformly from `choices` (the same draws as before `choices` existed when it is PATTERNS)."""
  pattern = pattern or choices[rng.integers(len(choices))]
  c0, c1 = random_colour(rng), random_colour(rng)
  d = coords.shape[1]
  if pattern == "checker":
    period = rng.uniform(0.08, 0.3)
    t = (np.floor(coords / period).astype(int).sum(axis=1) % 2).astype(float)
  elif pattern == "noise":
    scale = rng.uniform(0.3, 1.0)
    t = _value_noise(rng, coords * scale)
  elif pattern == "stripes":
    direction = rng.normal(size=d)
    direction /= np.linalg.norm(direction)
    freq = rng.uniform(3.0, 12.0)
    t = 0.5 + 0.5 * np.sin(2 * np.pi * freq * coords @ direction)
  elif pattern == "gradient":
    direction = rng.normal(size=d)
    direction /= np.linalg.norm(direction)
    proj = coords @ direction
    t = (proj - proj.min()) / max(np.ptp(proj), 1e-9)
  else:
    raise ValueError(f"unknown pattern {pattern!r}; choose from {PATTERNS}")
  return (1 - t)[:, None] * c0 + t[:, None] * c1


def texture_image(
  rng: np.random.Generator, size: int = 256, pattern: str | None = None, choices: tuple[str, ...] = PATTERNS
) -> np.ndarray:
  """An (size, size, 3) uint8 texture tile; patterns wrap in [0, 1)^2 except gradients."""
  u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)
  coords = np.stack([u.ravel(), v.ravel()], axis=1)
  rgb = pattern_field(rng, coords, pattern, choices).reshape(size, size, 3)
  return np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)
