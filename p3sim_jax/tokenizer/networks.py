"""HLQ networks (Flax NNX): patch-local encoder, non-local decoder, coarse head.

Locality of the encoder holds by construction: the wavelet image is cut into patches
that become separate batch elements before the first convolution, so every conv's zero
padding is the patch border and no operation ever mixes two patches. (Tests check it
by perturbing one patch.) The decoder runs on the whole patch grid with 3x3 convs, so
each patch's reconstruction sees its neighbours' codes, as in the paper.

Convs and matmuls take `compute_dtype` inputs (bf16 by default: ~2x faster convs on
this CPU's AMX) and accumulate in fp32; parameters, the code projection, FSQ and the
outputs stay fp32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from p3sim_jax.tokenizer.config import HLQConfig


def patchify(x: jax.Array, p: int) -> jax.Array:
  """(B, H, W, C) -> (B, H/p, W/p, p, p, C)."""
  b, h, w, c = x.shape
  x = x.reshape(b, h // p, p, w // p, p, c)
  return x.transpose(0, 1, 3, 2, 4, 5)


def unpatchify(x: jax.Array) -> jax.Array:
  """(B, nh, nw, p, p, C) -> (B, nh*p, nw*p, C)."""
  b, nh, nw, p, q, c = x.shape
  return x.transpose(0, 1, 3, 2, 4, 5).reshape(b, nh * p, nw * q, c)


def depth_to_space(x: jax.Array, r: int = 2) -> jax.Array:
  """(B, h, w, r*r*C) -> (B, r*h, r*w, C)."""
  if r == 1:
    return x
  b, h, w, c = x.shape
  x = x.reshape(b, h, w, r, r, c // (r * r)).transpose(0, 1, 3, 2, 4, 5)
  return x.reshape(b, h * r, w * r, c // (r * r))


def _dtype(cfg: HLQConfig):
  return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


def conv(cfg, cin, cout, k, *, strides=1, padding="SAME", zero_init=False, rngs):
  kw = {"kernel_init": nnx.initializers.zeros} if zero_init else {}
  return nnx.Conv(
    cin,
    cout,
    (k, k),
    strides=strides,
    padding=padding,
    dtype=_dtype(cfg),
    preferred_element_type=jnp.float32,
    rngs=rngs,
    **kw,
  )


def linear(cfg, cin, cout, *, rngs, fp32=False):
  return nnx.Linear(
    cin, cout, dtype=jnp.float32 if fp32 else _dtype(cfg), preferred_element_type=jnp.float32, rngs=rngs
  )


class ResBlock(nnx.Module):
  """x + conv(silu(conv(silu(x)))), 3x3 'SAME'; the second conv starts at zero."""

  def __init__(self, cfg: HLQConfig, width: int, *, rngs: nnx.Rngs):
    self.conv1 = conv(cfg, width, width, 3, rngs=rngs)
    self.conv2 = conv(cfg, width, width, 3, zero_init=True, rngs=rngs)

  def __call__(self, x):
    return x + self.conv2(jax.nn.silu(self.conv1(jax.nn.silu(x))))


class PatchLocalEncoder(nnx.Module):
  """Wavelet image (B, H/2, W/2, 4C) -> pre-quantization codes (B, H/P, W/P, n_codes, d)."""

  def __init__(self, cfg: HLQConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    widths, blocks = cfg.encoder_widths, cfg.encoder_blocks
    self.conv_in = conv(cfg, 4 * cfg.channels, widths[0], 3, rngs=rngs)
    self.stages = nnx.List([nnx.List([ResBlock(cfg, w, rngs=rngs) for _ in range(n)]) for w, n in zip(widths, blocks)])
    self.downs = nnx.List(
      [conv(cfg, a, b, 2, strides=2, padding="VALID", rngs=rngs) for a, b in zip(widths[:-1], widths[1:])]
    )
    side = (cfg.patch // 2) // 2 ** (len(widths) - 1)
    self.hidden = linear(cfg, side * side * widths[-1], cfg.encoder_hidden, rngs=rngs)
    self.out = linear(cfg, cfg.encoder_hidden, cfg.n_codes * cfg.code_dim, rngs=rngs, fp32=True)

  def __call__(self, wavelet_image: jax.Array) -> jax.Array:
    cfg = self.cfg
    q = cfg.patch // 2  # patch side in the wavelet image
    patches = patchify(wavelet_image, q)  # (B, nh, nw, q, q, 4C)
    b, nh, nw = patches.shape[:3]
    x = self.conv_in(patches.reshape(b * nh * nw, q, q, patches.shape[-1]))  # a patch per row
    for i, stage in enumerate(self.stages):
      if i:
        x = self.downs[i - 1](jax.nn.silu(x))
      for block in stage:
        x = block(x)
    x = jax.nn.silu(self.hidden(jax.nn.silu(x.reshape(x.shape[0], -1))))
    return self.out(x).reshape(b, nh, nw, cfg.n_codes, cfg.code_dim)


class NonLocalDecoder(nnx.Module):
  """Quantized codes (B, nh, nw, n_codes, d) -> wavelet image (B, H/2, W/2, 4C)."""

  def __init__(self, cfg: HLQConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    gw = cfg.decoder_grid_width
    self.embed = linear(cfg, cfg.n_codes * cfg.code_dim, gw, rngs=rngs, fp32=True)
    self.grid_blocks = nnx.List([ResBlock(cfg, gw, rngs=rngs) for _ in range(cfg.decoder_grid_blocks)])
    self.ups = nnx.List()
    self.up_blocks = nnx.List()
    w_in = gw
    for w in cfg.decoder_widths:
      self.ups.append(conv(cfg, w_in, 4 * w, 1, rngs=rngs))  # then depth_to_space
      self.up_blocks.append(ResBlock(cfg, w, rngs=rngs))
      w_in = w
    self.final_factor = (cfg.patch // 2) // 2 ** len(cfg.decoder_widths)
    self.out = conv(cfg, w_in, self.final_factor**2 * 4 * cfg.channels, 3, rngs=rngs)

  def __call__(self, codes: jax.Array) -> jax.Array:
    b, nh, nw = codes.shape[:3]
    x = self.embed(codes.reshape(b, nh, nw, -1))
    for block in self.grid_blocks:
      x = block(x)
    for up, block in zip(self.ups, self.up_blocks):
      x = block(depth_to_space(up(jax.nn.silu(x))))
    return depth_to_space(self.out(jax.nn.silu(x)), self.final_factor)


class CoarseHead(nnx.Module):
  """Coarse code alone (B, nh, nw, d) -> preview (B, nh*cells, nw*cells, C); per patch."""

  def __init__(self, cfg: HLQConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    h = cfg.coarse_hidden
    self.fc1 = linear(cfg, cfg.code_dim, h, rngs=rngs, fp32=True)
    self.fc2 = linear(cfg, h, h, rngs=rngs, fp32=True)
    self.fc3 = linear(cfg, h, cfg.coarse_cells**2 * cfg.channels, rngs=rngs, fp32=True)

  def __call__(self, coarse_code: jax.Array) -> jax.Array:
    cfg = self.cfg
    b, nh, nw, _ = coarse_code.shape
    x = self.fc3(jax.nn.silu(self.fc2(jax.nn.silu(self.fc1(coarse_code)))))
    x = x.reshape(b, nh, nw, cfg.coarse_cells, cfg.coarse_cells, cfg.channels)
    return unpatchify(x)
