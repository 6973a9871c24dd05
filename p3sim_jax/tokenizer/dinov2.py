"""DINOv2 features in JAX from a local `transformers` checkpoint, and a perceptual distance.

The paper's RGB quantizer trains with l1 plus a DINOv2 perceptual loss. This module runs the
ViT forward pass (patch embedding, [CLS] and interpolated position embeddings, pre-norm
blocks with layer scale, the final LayerNorm) on the weights of a `save_pretrained`
directory (config.json + model.safetensors, such as facebook/dinov2-small's); nothing is
downloaded and torch is not needed. `tests/test_dinov2.py` checks the hidden states against
transformers' own model.

The distance (`loss.perceptual=dinov2:DIR`): both images are mapped from [-1, 1] to
ImageNet-normalised pixels and resized so that one 14 px DINOv2 patch covers `STRIDE` (8)
pixels of the input (a 64 px crop is seen as 112 px, an 8 x 8 token grid). The patch tokens
of the last `LAYERS` (4) blocks, each through the final LayerNorm (DINOv2's
get_intermediate_layers(norm=True)), are unit-normalised along channels as LPIPS does; the
distance per image is the sum over those layers of the mean over tokens of the squared
difference. Only the MLP blocks of ViT-S/B/L are supported (not ViT-g's SwiGLU, nor
register tokens).
"""

from __future__ import annotations

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

STRIDE = 8
LAYERS = 4
MEAN = np.asarray([0.485, 0.456, 0.406], np.float32)
STD = np.asarray([0.229, 0.224, 0.225], np.float32)

# transformers' module names (in memory) -> the hub's (on disk): both are accepted
_ALIASES = {
  "attention.q_proj": "attention.attention.query",
  "attention.k_proj": "attention.attention.key",
  "attention.v_proj": "attention.attention.value",
  "attention.o_proj": "attention.output.dense",
}


def load_dinov2(path: str) -> tuple[dict, dict]:
  """-> (facts of the config, params: {hub-style name: float32 array}) from a directory."""
  from safetensors.numpy import load_file

  if not os.path.isdir(path):
    raise FileNotFoundError(f"DINOv2 checkpoint directory {path!r} does not exist")
  with open(os.path.join(path, "config.json")) as f:
    cfg = json.load(f)
  if cfg.get("model_type") not in (None, "dinov2"):
    raise ValueError(f"{path!r} holds a {cfg.get('model_type')!r} model, not dinov2")
  if cfg.get("use_swiglu_ffn"):
    raise ValueError(f"{path!r}: SwiGLU blocks (ViT-g) are not supported")
  if cfg.get("hidden_act", "gelu") != "gelu":
    raise ValueError(f"{path!r}: activation {cfg.get('hidden_act')!r} is not supported (gelu)")
  files = sorted(f for f in os.listdir(path) if f.endswith(".safetensors"))
  if not files:
    raise FileNotFoundError(f"no .safetensors weights in {path!r} (save_pretrained writes model.safetensors)")
  params = {}
  for f in files:
    for k, v in load_file(os.path.join(path, f)).items():
      k = k.removeprefix("dinov2.")
      for a, b in _ALIASES.items():
        k = k.replace(a, b)
      params[k] = np.asarray(v, np.float32)
  facts = {
    "hidden": int(cfg["hidden_size"]),
    "layers": int(cfg["num_hidden_layers"]),
    "heads": int(cfg["num_attention_heads"]),
    "patch": int(cfg["patch_size"]),
    "eps": float(cfg.get("layer_norm_eps", 1e-6)),
  }
  needed = ["embeddings.cls_token", "embeddings.position_embeddings", "embeddings.patch_embeddings.projection.weight"]
  needed += [f"encoder.layer.{facts['layers'] - 1}.mlp.fc2.weight", "layernorm.weight"]
  missing = [k for k in needed if k not in params]
  if missing:
    raise ValueError(f"{path!r} is not a DINOv2 checkpoint; missing {missing}")
  return facts, params


def _cubic(t: np.ndarray, a: float = -0.75) -> np.ndarray:
  """The 4 bicubic convolution weights for fractional offsets t (PyTorch's, A = -0.75)."""
  t = t[..., None] + np.asarray([1.0, 0.0, -1.0, -2.0])
  x = np.abs(t)
  return np.where(
    x <= 1, ((a + 2) * x - (a + 3)) * x * x + 1, np.where(x < 2, ((a * x - 5 * a) * x + 8 * a) * x - 4 * a, 0.0)
  )


@functools.lru_cache(maxsize=64)
def bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
  """(n_out, n_in) matrix of torch.nn.functional.interpolate(mode="bicubic",
  align_corners=False, size=n_out) along one axis (edge indices clamped)."""
  scale = n_in / n_out
  src = (np.arange(n_out) + 0.5) * scale - 0.5
  base = np.floor(src)
  w = _cubic(src - base)
  m = np.zeros((n_out, n_in))
  for k in range(4):
    idx = np.clip(base.astype(int) - 1 + k, 0, n_in - 1)
    np.add.at(m, (np.arange(n_out), idx), w[:, k])
  return m.astype(np.float32)


def _layer_norm(x, w, b, eps):
  mu = jnp.mean(x, -1, keepdims=True)
  var = jnp.mean((x - mu) ** 2, -1, keepdims=True)
  return (x - mu) * jax.lax.rsqrt(var + eps) * w + b


def _linear(x, params, name):
  return x @ params[f"{name}.weight"].T + params[f"{name}.bias"]


def hidden_states(facts: dict, params: dict, pixels) -> list[jax.Array]:
  """transformers' Dinov2Model(pixel_values, output_hidden_states=True).hidden_states for
  pixels (B, H, W, 3), ImageNet-normalised, H and W multiples of the patch: the embeddings
  and every block's output (before the final LayerNorm), each (B, 1 + h*w, hidden)."""
  b, H, W, _ = pixels.shape
  p, d, heads = facts["patch"], facts["hidden"], facts["heads"]
  h, w = H // p, W // p
  if h * p != H or w * p != W:
    raise ValueError(f"DINOv2 input {H}x{W} is not a multiple of its patch {p}")
  kernel = params["embeddings.patch_embeddings.projection.weight"]  # (d, 3, p, p)
  patches = pixels.reshape(b, h, p, w, p, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, h * w, p * p * 3)
  x = (
    patches @ kernel.transpose(2, 3, 1, 0).reshape(p * p * 3, d) + params["embeddings.patch_embeddings.projection.bias"]
  )
  pos = params["embeddings.position_embeddings"]  # (1, 1 + n*n, d)
  n = int(round(np.sqrt(pos.shape[1] - 1)))
  grid = pos[0, 1:].reshape(n, n, d)
  if (h, w) != (n, n):  # as transformers: bicubic, align_corners=False
    grid = jnp.einsum("yi,xj,ijd->yxd", bicubic_matrix(n, h), bicubic_matrix(n, w), grid)
  pos = jnp.concatenate([pos[0, :1], grid.reshape(h * w, d)], 0)
  cls = jnp.broadcast_to(params["embeddings.cls_token"].reshape(1, 1, d), (b, 1, d))
  x = jnp.concatenate([cls, x], 1) + pos
  states = [x]
  eps, hd = facts["eps"], d // heads
  for i in range(facts["layers"]):
    L = f"encoder.layer.{i}"
    y = _layer_norm(x, params[f"{L}.norm1.weight"], params[f"{L}.norm1.bias"], eps)
    q, k, v = (
      _linear(y, params, f"{L}.attention.attention.{t}").reshape(b, -1, heads, hd) for t in ("query", "key", "value")
    )
    att = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) * hd**-0.5, -1)
    y = jnp.einsum("bhqk,bkhd->bqhd", att, v).reshape(b, -1, d)
    x = x + _linear(y, params, f"{L}.attention.output.dense") * params[f"{L}.layer_scale1.lambda1"]
    y = _layer_norm(x, params[f"{L}.norm2.weight"], params[f"{L}.norm2.bias"], eps)
    y = _linear(jax.nn.gelu(_linear(y, params, f"{L}.mlp.fc1"), approximate=False), params, f"{L}.mlp.fc2")
    x = x + y * params[f"{L}.layer_scale2.lambda1"]
    states.append(x)
  return states


def final_norm(facts: dict, params: dict, x):
  return _layer_norm(x, params["layernorm.weight"], params["layernorm.bias"], facts["eps"])


def to_pixels(x, patch: int, stride: int = STRIDE):
  """Images (B, H, W, 3) in [-1, 1] -> ImageNet-normalised pixels, resized (bilinear) so that
  one patch covers `stride` input pixels."""
  b, H, W, _ = x.shape
  size = (b, max(1, round(H / stride)) * patch, max(1, round(W / stride)) * patch, 3)
  x = jax.image.resize((x + 1.0) * 0.5, size, "bilinear")
  return (x - MEAN) / STD


def make_distance(facts: dict, layers: int = LAYERS, stride: int = STRIDE):
  def distance(params, x, y):
    both = to_pixels(jnp.concatenate([x, y], 0), facts["patch"], stride)
    total = 0.0
    for s in hidden_states(facts, params, both)[-layers:]:
      f = final_norm(facts, params, s)[:, 1:]
      f = f / (jnp.sqrt(jnp.sum(f * f, -1, keepdims=True)) + 1e-10)
      fx, fy = jnp.split(f, 2, axis=0)
      total = total + jnp.mean(jnp.sum((fx - fy) ** 2, -1), axis=1)
    return total

  return distance


def build(checkpoint: str):
  """The perceptual-network builder (perceptual.register_feature_network("dinov2", ...))."""
  if not checkpoint:
    raise ValueError(
      "the dinov2 perceptual network needs a local checkpoint directory (loss.perceptual=dinov2:DIR, "
      "e.g. a transformers save_pretrained copy of facebook/dinov2-small); nothing is downloaded"
    )
  facts, params = load_dinov2(checkpoint)
  layers = min(LAYERS, facts["layers"])
  return {k: jnp.asarray(v) for k, v in params.items() if k != "embeddings.mask_token"}, make_distance(facts, layers)
