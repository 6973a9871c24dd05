"""Codec: the validated integer-code interface to a trained HLQ, and its directory format.

A codec directory holds
  codec.json   {"format": "p3sim-hlq-codec", "version": 1, "config": HLQConfig fields,
                "identity": ..., "meta": {...free-form: training step, metrics...}}
  params.npz   float32 parameters, keys are '/'-joined NNX state paths
It is written to a temporary sibling and renamed into place, so a directory named like a
codec is complete. `codec.identity` = modality, shape facts and a hash of the config and
the weights: equal identities mean equal codes for equal inputs.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from geometry import validation
from p3sim_jax.atomic_dir import atomic_directory
from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.fsq import FSQ
from p3sim_jax.tokenizer.hlq import HLQ
from p3sim_jax.tokenizer.modality import from_model, to_model

FORMAT = "p3sim-hlq-codec"
VERSION = 1


def abstract_model(cfg: HLQConfig) -> HLQ:
  """The model's structure with shape-only parameters (no compute)."""
  return nnx.eval_shape(lambda: HLQ(cfg, rngs=nnx.Rngs(0)))


class CodecError(ValueError):
  """A codec directory or an input that does not fit the codec."""


def _flat_params(params: nnx.State) -> dict[str, np.ndarray]:
  flat = nnx.to_flat_state(params)
  return {
    "/".join(str(k) for k in path): np.asarray(v.get_value() if hasattr(v, "get_value") else v.value)
    for path, v in flat
  }


def _flat_shapes(state: nnx.State) -> dict[str, tuple]:
  return {
    "/".join(str(k) for k in path): tuple(getattr(v, "get_value", lambda v=v: v.value)().shape)
    for path, v in nnx.to_flat_state(state)
  }


def weights_hash(cfg: HLQConfig, params: nnx.State) -> str:
  h = hashlib.sha256(cfg.to_json().encode())
  for k, v in sorted(_flat_params(params).items()):
    h.update(k.encode())
    h.update(np.ascontiguousarray(v, np.float32).tobytes())
  return h.hexdigest()


def make_identity(cfg: HLQConfig, params: nnx.State) -> str:
  levels = "-".join(str(l) for l in cfg.levels)
  return f"hlq-{cfg.modality}-p{cfg.patch}-c{cfg.n_codes}-L{levels}-{weights_hash(cfg, params)[:16]}"


@functools.lru_cache(maxsize=16)
def _compiled(cfg: HLQConfig):
  """(graphdef, encode, decode, decode_coarse) jitted once per config, shared by codecs."""
  graphdef, _ = nnx.split(abstract_model(cfg))

  def enc(p, x):
    return nnx.merge(graphdef, p).encode_indexes(to_model(cfg, x))

  def dec(p, idx):
    return from_model(cfg, nnx.merge(graphdef, p).decode_indexes(idx))

  def dec_coarse(p, idx):
    size = (idx.shape[1] * cfg.patch, idx.shape[2] * cfg.patch)
    return from_model(cfg, nnx.merge(graphdef, p).coarse_from_indexes(idx, size))

  def dec_latents(p, z):
    return from_model(cfg, nnx.merge(graphdef, p).decode_codes(z))

  return graphdef, jax.jit(enc), jax.jit(dec), jax.jit(dec_coarse), jax.jit(dec_latents)


def batch_bucket(n: int) -> int:
  """The batch size a codec call of n frames runs at: the next power of two, so the frames
  of batches of any size reuse a handful of compiled shapes (the padding frames are dropped)."""
  return 1 << max(int(n) - 1, 0).bit_length()


def _pad_batch(x: np.ndarray) -> np.ndarray:
  b = x.shape[0]
  return np.concatenate([x, np.zeros((batch_bucket(b) - b,) + x.shape[1:], x.dtype)]) if batch_bucket(b) > b else x


class Codec:
  """encode: (B, H, W, C) float32 -> int32 (B, H/P, W/P, n_codes); decode: the inverse map.

  Each call is one jitted call at a bucketed batch size (`batch_bucket`: B padded to a power
  of two with zero frames / codes, whose outputs are dropped): the model maps every frame
  on its own, so the padding changes nothing, and calls of any B compile a handful of shapes.
  Results come back as host NumPy arrays.
  """

  def __init__(self, cfg: HLQConfig, params: nnx.State, meta: dict | None = None):
    self.config = cfg
    self.meta = dict(meta or {})
    self._graphdef, self._encode, self._decode, self._decode_coarse, self._decode_latents = _compiled(cfg)
    _check_same_structure(nnx.state(abstract_model(cfg)), params, "codec parameters")
    self._params = params
    self.identity = make_identity(cfg, params)

  modality = property(lambda self: self.config.modality)
  patch = property(lambda self: self.config.patch)
  n_codes = property(lambda self: self.config.n_codes)
  channels = property(lambda self: self.config.channels)
  codebook_size = property(lambda self: int(np.prod(self.config.levels)))
  params = property(lambda self: self._params)

  def _bucketed(self, fn, x: np.ndarray) -> np.ndarray:
    # the padding is cut on the host: slicing the device array would compile a slice per B
    return np.asarray(fn(self._params, _pad_batch(x)))[: x.shape[0]]

  def encode(self, x) -> np.ndarray:
    """(B, H, W, C) float32 in user units -> int32 codes (B, H/P, W/P, n_codes)."""
    return self._bucketed(self._encode, self.validate_input(x))

  def decode(self, codes) -> np.ndarray:
    """int codes (B, h, w, n_codes) -> (B, h*P, w*P, C) float32 in user units."""
    return self._bucketed(self._decode, self.validate_codes(codes))

  @functools.cached_property
  def codebook(self) -> np.ndarray:
    """(codebook_size, d) float32 (read-only): the FSQ latent of each code index, in index order."""
    book = np.array(FSQ(self.config.levels).all_codes(), np.float32)
    book.flags.writeable = False
    return book

  def decode_latents(self, latents) -> np.ndarray:
    """float latents (B, h, w, n_codes, d) in [-1, 1] -> (B, h*P, w*P, C) float32 in user
    units. `codebook[codes]` gives what `decode(codes)` decodes; a point between the code
    book's entries (an expected latent, simulator/readout.py) decodes through the same network."""
    return self._bucketed(self._decode_latents, self.validate_latents(latents))

  def decode_coarse(self, codes) -> np.ndarray:
    """Reconstruction from the coarse code alone, upsampled to (B, h*P, w*P, C)."""
    return self._bucketed(self._decode_coarse, self.validate_codes(codes))

  def validate_input(self, x) -> np.ndarray:
    name = f"{self.modality} codec encode"
    shape = getattr(x, "shape", None)
    if shape is None or len(shape) != 4:
      raise CodecError(f"{name}: expected (B, H, W, {self.channels}), got shape {shape}")
    b, h, w, c = shape
    if c != self.channels:
      raise CodecError(f"{name}: expected {self.channels} channel(s), got {c} (shape {shape})")
    if h % self.patch or w % self.patch or h == 0 or w == 0:
      raise CodecError(f"{name}: H and W must be positive multiples of the patch {self.patch}, got {h}x{w}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
      raise CodecError(f"{name}: expected float input, got {x.dtype}")
    if b == 0:
      raise CodecError(f"{name}: empty batch (shape {shape}); encode at least one frame")
    # The validity contract (docs/validity.md): rgb in [0, 1]; depth 0/NaN/+inf = no
    # measurement, negative is an error; flow finite.
    host = np.asarray(x, np.float32)
    if self.modality == "rgb":
      problem = validation.rgb_problem(host)
    elif self.modality == "depth":
      problem = validation.depth_problem(host)
    else:
      problem = None if np.all(np.isfinite(host)) else "has NaN or infinite values"
    if problem:
      raise CodecError(f"{name}: input {problem}")
    return host

  def validate_codes(self, codes) -> np.ndarray:
    shape = getattr(codes, "shape", None)
    if shape is None or len(shape) != 4 or shape[-1] != self.n_codes:
      raise CodecError(f"{self.modality} codec decode: expected (B, h, w, {self.n_codes}) codes, got shape {shape}")
    if not jnp.issubdtype(codes.dtype, jnp.integer):
      raise CodecError(f"{self.modality} codec decode: codes must be integers, got {codes.dtype}")
    host = np.asarray(codes)  # checked on the host: a device reduction would compile per shape
    if host.shape[0] == 0:
      raise CodecError(f"{self.modality} codec decode: empty batch (shape {shape})")
    lo, hi = int(host.min()), int(host.max())
    if lo < 0 or hi >= self.codebook_size:
      raise CodecError(
        f"{self.modality} codec decode: codes must lie in [0, {self.codebook_size}), got range [{lo}, {hi}]"
      )
    return host.astype(np.int32)

  def validate_latents(self, latents) -> np.ndarray:
    name = f"{self.modality} codec decode_latents"
    d = len(self.config.levels)
    shape = getattr(latents, "shape", None)
    if shape is None or len(shape) != 5 or shape[-2:] != (self.n_codes, d):
      raise CodecError(f"{name}: expected (B, h, w, {self.n_codes}, {d}) latents, got shape {shape}")
    if not jnp.issubdtype(latents.dtype, jnp.floating):
      raise CodecError(f"{name}: latents must be floats, got {latents.dtype}")
    host = np.asarray(latents, np.float32)
    if host.shape[0] == 0:
      raise CodecError(f"{name}: empty batch (shape {shape})")
    if not np.all(np.isfinite(host)) or np.abs(host).max() > 1.0 + 1e-5:
      raise CodecError(f"{name}: latents must be finite and lie in [-1, 1] (the FSQ code book's box)")
    return host

  def __repr__(self):
    return f"Codec({self.identity})"


def _check_same_structure(template: nnx.State, params: nnx.State, what: str):
  want, got = _flat_shapes(template), _flat_shapes(params)
  missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
  wrong = sorted(k for k in set(want) & set(got) if want[k] != got[k])
  if missing or extra or wrong:
    parts = []
    if missing:
      parts.append(f"missing {missing[:3]}")
    if extra:
      parts.append(f"unexpected {extra[:3]}")
    if wrong:
      parts.append("shape mismatch " + ", ".join(f"{k}: config wants {want[k]}, got {got[k]}" for k in wrong[:3]))
    raise CodecError(f"{what} do not fit the config: " + "; ".join(parts))


def save_codec(path: str, cfg: HLQConfig, params: nnx.State, meta: dict | None = None) -> str:
  """Write a codec directory atomically; returns its identity."""
  identity = make_identity(cfg, params)
  with atomic_directory(path) as tmp:
    np.savez(os.path.join(tmp, "params.npz"), **_flat_params(params))
    with open(os.path.join(tmp, "codec.json"), "w") as f:
      json.dump(
        {"format": FORMAT, "version": VERSION, "config": cfg.to_dict(), "identity": identity, "meta": meta or {}},
        f,
        indent=1,
        sort_keys=True,
      )
  return identity


def load_codec(path: str, expect: HLQConfig | None = None) -> Codec:
  """Load a codec directory. With `expect`, a different config is an error naming the fields."""
  meta_path = os.path.join(path, "codec.json")
  if not os.path.exists(meta_path):
    raise CodecError(f"{path!r} is not a codec directory (no codec.json)")
  try:
    with open(meta_path) as f:
      info = json.load(f)
  except (OSError, ValueError) as e:  # ValueError: JSONDecodeError, UnicodeDecodeError
    raise CodecError(f"{meta_path!r} is not readable JSON ({e}); the codec directory is corrupt") from e
  if not isinstance(info, dict):
    raise CodecError(f"{meta_path!r} must hold a JSON object, got {type(info).__name__}")
  if info.get("format") != FORMAT or info.get("version") != VERSION:
    raise CodecError(f"{path!r}: format {info.get('format')} v{info.get('version')}, expected {FORMAT} v{VERSION}")
  try:
    cfg = HLQConfig.from_dict(info["config"])
  except (TypeError, ValueError, KeyError, AttributeError) as e:
    raise CodecError(f"{path!r}: bad config: {e}") from e
  if expect is not None and cfg != expect:
    diffs = ", ".join(f"{k}: checkpoint {a!r} vs expected {b!r}" for k, (a, b) in cfg.diff(expect).items())
    raise CodecError(f"codec {path!r} was trained with another config: {diffs}")
  template = nnx.state(abstract_model(cfg))
  params_path = os.path.join(path, "params.npz")
  try:
    with np.load(params_path, allow_pickle=False) as f:
      arrays = {k: f[k] for k in f.files}
  except Exception as e:  # missing, truncated or not a zip: numpy raises many types
    raise CodecError(f"{params_path!r} cannot be read ({type(e).__name__}: {e}); the codec directory is corrupt") from e
  params = _unflatten_like(template, arrays, path)
  codec = Codec(cfg, params, info.get("meta"))
  if info.get("identity") and info["identity"] != codec.identity:
    raise CodecError(
      f"{path!r}: weights do not match the recorded identity "
      f"{info['identity']} (got {codec.identity}); the directory is corrupt"
    )
  return codec


def _unflatten_like(template: nnx.State, arrays: dict[str, np.ndarray], where: str) -> nnx.State:
  flat = nnx.to_flat_state(template)
  want = {"/".join(str(k) for k in p): v for p, v in flat}
  missing = sorted(set(want) - set(arrays))
  extra = sorted(set(arrays) - set(want))
  wrong = sorted(k for k in set(want) & set(arrays) if tuple(want[k].shape) != arrays[k].shape)
  if missing or extra or wrong:
    msg = []
    if missing:
      msg.append(f"missing {missing[:3]}")
    if extra:
      msg.append(f"unexpected {extra[:3]}")
    if wrong:
      msg.append(
        "shape mismatch "
        + ", ".join(f"{k}: config wants {tuple(want[k].shape)}, file has {arrays[k].shape}" for k in wrong[:3])
      )
    raise CodecError(f"{where}: parameters do not fit the config: " + "; ".join(msg))
  leaves = [jnp.asarray(arrays["/".join(str(k) for k in p)]) for p, _ in flat]
  return nnx.from_flat_state([(p, v.replace(leaf)) for (p, v), leaf in zip(flat, leaves)])
