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
  facts = config_facts(cfg)
  needed = ["embeddings.cls_token", "embeddings.position_embeddings", "embeddings.patch_embeddings.projection.weight"]
  needed += [f"encoder.layer.{facts['layers'] - 1}.mlp.fc2.weight", "layernorm.weight"]
  missing = [k for k in needed if k not in params]
  if missing:
    raise ValueError(f"{path!r} is not a DINOv2 checkpoint; missing {missing}")
  return facts, params


def config_facts(cfg: dict) -> dict:
  """What the forward pass needs from a DINOv2 config.json."""
  return {
    "hidden": int(cfg["hidden_size"]),
    "layers": int(cfg["num_hidden_layers"]),
    "heads": int(cfg["num_attention_heads"]),
    "patch": int(cfg["patch_size"]),
    "eps": float(cfg.get("layer_norm_eps", 1e-6)),
  }


# The published ViT/14 DINOv2s (facebook/dinov2-{small,base,large}'s config.json: MLP ratio 4,
# position embeddings for 518 px). experiments.plan compiles with these shapes when no
# checkpoint is on the planning host: an ahead-of-time compile needs no weights.
ARCHITECTURES = {
  "small": {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6},
  "base": {"hidden_size": 768, "num_hidden_layers": 12, "num_attention_heads": 12},
  "large": {"hidden_size": 1024, "num_hidden_layers": 24, "num_attention_heads": 16},
}
_HUB_DEFAULTS = {"patch_size": 14, "image_size": 518, "mlp_ratio": 4, "layer_norm_eps": 1e-6, "num_channels": 3}


def param_shapes(cfg: dict) -> dict[str, tuple[int, ...]]:
  """The shapes of the parameters `build` loads (hub-style names, no mask token) for a
  config.json; missing fields take transformers' Dinov2Config defaults."""
  d, p = int(cfg["hidden_size"]), int(cfg.get("patch_size", 14))
  mlp = int(d * cfg.get("mlp_ratio", 4))
  n = int(cfg.get("image_size", 224)) // p
  shapes = {
    "embeddings.cls_token": (1, 1, d),
    "embeddings.position_embeddings": (1, 1 + n * n, d),
    "embeddings.patch_embeddings.projection.weight": (d, int(cfg.get("num_channels", 3)), p, p),
    "embeddings.patch_embeddings.projection.bias": (d,),
    "layernorm.weight": (d,),
    "layernorm.bias": (d,),
  }
  for i in range(int(cfg["num_hidden_layers"])):
    L = f"encoder.layer.{i}"
    for name in ("norm1", "norm2"):
      shapes[f"{L}.{name}.weight"] = shapes[f"{L}.{name}.bias"] = (d,)
    for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value"):
      shapes[f"{L}.{name}.weight"], shapes[f"{L}.{name}.bias"] = (d, d), (d,)
    shapes[f"{L}.attention.output.dense.weight"], shapes[f"{L}.attention.output.dense.bias"] = (d, d), (d,)
    shapes[f"{L}.layer_scale1.lambda1"] = shapes[f"{L}.layer_scale2.lambda1"] = (d,)
    shapes[f"{L}.mlp.fc1.weight"], shapes[f"{L}.mlp.fc1.bias"] = (mlp, d), (mlp,)
    shapes[f"{L}.mlp.fc2.weight"], shapes[f"{L}.mlp.fc2.bias"] = (d, mlp), (d,)
  return shapes


def build_abstract(spec: str):
  """(parameter ShapeDtypeStructs, distance_fn) of a DINOv2 without its weights: `spec` is a
  checkpoint directory (only its config.json is read) or a name in ARCHITECTURES."""
  if spec in ARCHITECTURES:
    cfg = {**_HUB_DEFAULTS, **ARCHITECTURES[spec]}
  elif os.path.isfile(os.path.join(spec, "config.json")):
    with open(os.path.join(spec, "config.json")) as f:
      cfg = json.load(f)
  else:
    raise FileNotFoundError(f"{spec!r} is neither a DINOv2 checkpoint directory nor one of {sorted(ARCHITECTURES)}")
  facts = config_facts(cfg)
  shapes = {k: jax.ShapeDtypeStruct(v, jnp.float32) for k, v in param_shapes(cfg).items()}
  return shapes, make_distance(facts, min(LAYERS, facts["layers"]))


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


def _block(facts: dict, params: dict, x):
  """One pre-norm block; params holds this layer's weights, named without the layer prefix."""
  b, _, d = x.shape
  heads, eps = facts["heads"], facts["eps"]
  hd = d // heads
  y = _layer_norm(x, params["norm1.weight"], params["norm1.bias"], eps)
  q, k, v = (
    _linear(y, params, f"attention.attention.{t}").reshape(b, -1, heads, hd) for t in ("query", "key", "value")
  )
  att = jax.nn.softmax(jnp.einsum("bqhd,bkhd->bhqk", q, k) * hd**-0.5, -1)
  y = jnp.einsum("bhqk,bkhd->bqhd", att, v).reshape(b, -1, d)
  x = x + _linear(y, params, "attention.output.dense") * params["layer_scale1.lambda1"]
  y = _layer_norm(x, params["norm2.weight"], params["norm2.bias"], eps)
  y = _linear(jax.nn.gelu(_linear(y, params, "mlp.fc1"), approximate=False), params, "mlp.fc2")
  return x + y * params["layer_scale2.lambda1"]


def hidden_states(facts: dict, params: dict, pixels, remat: bool = False) -> list[jax.Array]:
  """transformers' Dinov2Model(pixel_values, output_hidden_states=True).hidden_states for
  pixels (B, H, W, 3), ImageNet-normalised, H and W multiples of the patch: the embeddings
  and every block's output (before the final LayerNorm), each (B, 1 + h*w, hidden).

  remat: the backward pass recomputes each block from its input instead of keeping its
  activations (the (B, heads, L, L) attention probabilities above all): at 256 px crops,
  L = 1025 tokens, these are 6 x 1025^2 x 4 bytes = 25 MB per image per block for ViT-S."""
  b, H, W, _ = pixels.shape
  p, d = facts["patch"], facts["hidden"]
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
  block = functools.partial(_block, facts)
  if remat:
    block = jax.checkpoint(block)
  for i in range(facts["layers"]):
    prefix = f"encoder.layer.{i}."
    x = block({k[len(prefix) :]: v for k, v in params.items() if k.startswith(prefix)}, x)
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


def make_distance(facts: dict, layers: int = LAYERS, stride: int = STRIDE, remat: bool = True):
  """distance(params, x, y) -> (B,), the perceptual loss's: x the reconstruction (differentiated),
  y the target. The two go through the network separately: the target's pass has no gradient,
  so it keeps nothing for the backward pass (one joint pass of both kept the target's
  activations too, and its backward pass computed their unused gradient). remat: see
  hidden_states."""

  def features(params, x):
    out = []
    for s in hidden_states(facts, params, to_pixels(x, facts["patch"], stride), remat=remat)[-layers:]:
      f = final_norm(facts, params, s)[:, 1:]
      out.append(f / (jnp.sqrt(jnp.sum(f * f, -1, keepdims=True)) + 1e-10))
    return out

  def distance(params, x, y):
    total = 0.0
    for fx, fy in zip(features(params, x), features(params, y)):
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
