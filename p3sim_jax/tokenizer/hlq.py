"""HLQ: Hierarchical Local Quantizer (wavelet -> patch-local encoder -> FSQ -> decoders).

Works in model space (see modality.py). The public, validating, integer-code API is
`Codec` in codec.py; this module is what training differentiates.
"""

from __future__ import annotations

import jax
from flax import nnx

from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.fsq import FSQ
from p3sim_jax.tokenizer.networks import CoarseHead, NonLocalDecoder, PatchLocalEncoder
from p3sim_jax.tokenizer.wavelet import haar_dwt, haar_idwt


class HLQ(nnx.Module):
  def __init__(self, cfg: HLQConfig, *, rngs: nnx.Rngs):
    self.cfg = cfg
    self.fsq = FSQ(cfg.levels)
    self.encoder = PatchLocalEncoder(cfg, rngs=rngs)
    self.decoder = NonLocalDecoder(cfg, rngs=rngs)
    self.coarse_head = CoarseHead(cfg, rngs=rngs)

  # --- continuous path (training) ------------------------------------------------
  def quantized(self, x_model: jax.Array) -> jax.Array:
    """Model-space image -> quantized codes (B, nh, nw, n_codes, d) in [-1, 1]."""
    return self.fsq.quantize(self.encoder(haar_dwt(x_model)))

  def decode_codes(self, codes: jax.Array) -> jax.Array:
    """Quantized codes -> model-space image (B, H, W, C)."""
    return haar_idwt(self.decoder(codes))

  def coarse_preview(self, codes: jax.Array) -> jax.Array:
    """Quantized codes -> low-resolution preview (B, H*cells/P, W*cells/P, C) from code 0."""
    return self.coarse_head(codes[..., 0, :])

  def __call__(self, x_model: jax.Array):
    codes = self.quantized(x_model)
    return {"codes": codes, "recon": self.decode_codes(codes), "coarse": self.coarse_preview(codes)}

  # --- integer codes ---------------------------------------------------------------
  def encode_indexes(self, x_model: jax.Array) -> jax.Array:
    return self.fsq.codes_to_indexes(self.quantized(x_model))

  def decode_indexes(self, indexes: jax.Array) -> jax.Array:
    return self.decode_codes(self.fsq.indexes_to_codes(indexes))

  def coarse_from_indexes(self, indexes: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Coarse-only reconstruction at full size (bilinear upsampling of the preview)."""
    preview = self.coarse_preview(self.fsq.indexes_to_codes(indexes))
    b, _, _, c = preview.shape
    return jax.image.resize(preview, (b, size[0], size[1], c), "linear")
