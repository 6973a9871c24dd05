"""HLQ tokenizers: patch-local FSQ quantizers for RGB, depth and optical flow.

from p3sim_jax.tokenizer import FSQ, HLQConfig, load_codec
codec = load_codec(path)     # encode / decode / decode_coarse, identity
"""

from p3sim_jax.tokenizer.codec import Codec, CodecError, load_codec, save_codec
from p3sim_jax.tokenizer.config import HLQConfig
from p3sim_jax.tokenizer.fsq import FSQ
from p3sim_jax.tokenizer.hlq import HLQ
from p3sim_jax.tokenizer.losses import LossConfig
from p3sim_jax.tokenizer.wavelet import haar_dwt, haar_idwt

__all__ = [
  "FSQ",
  "HLQ",
  "HLQConfig",
  "LossConfig",
  "Codec",
  "CodecError",
  "load_codec",
  "save_codec",
  "haar_dwt",
  "haar_idwt",
]
