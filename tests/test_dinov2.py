"""DINOv2 in JAX (p3sim_jax/tokenizer/dinov2.py) against transformers' torch model.

A randomly initialised small DINOv2 is saved with save_pretrained (nothing downloaded); its
JAX hidden states must equal torch's to float tolerance, at the checkpoint's own grid and at
other (non-square) grids, where the position embeddings are interpolated bicubically."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytestmark = pytest.mark.slow  # a jitted train step through DINOv2 and torch: minutes on 2 cores

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
  cfg = transformers.Dinov2Config(
    hidden_size=32,
    num_hidden_layers=5,
    num_attention_heads=4,
    mlp_ratio=2,
    image_size=56,
    patch_size=14,
    layerscale_value=0.5,
  )
  torch.manual_seed(0)
  model = transformers.Dinov2Model(cfg).eval()
  with torch.no_grad():  # random values everywhere (norm scales, layer scales, biases, [CLS])
    for p in model.parameters():
      p.copy_(torch.randn_like(p) * (0.3 if p.ndim > 1 else 0.2) + (1.0 if p.ndim == 1 and p.shape[0] == 32 else 0.0))
  path = tmp_path_factory.mktemp("dinov2") / "tiny"
  model.save_pretrained(str(path))
  return str(path), model


@pytest.mark.parametrize("hw", [(56, 56), (84, 112), (28, 42)])
def test_hidden_states_equal_the_torch_reference(checkpoint, hw):
  from p3sim_jax.tokenizer.dinov2 import final_norm, hidden_states, load_dinov2

  path, model = checkpoint
  rng = np.random.default_rng(hw[0])
  pixels = rng.normal(0, 1, (2, *hw, 3)).astype(np.float32)
  with torch.no_grad():
    out = model(torch.from_numpy(pixels.transpose(0, 3, 1, 2)), output_hidden_states=True)
  facts, params = load_dinov2(path)
  ours = jax.jit(lambda p, x: hidden_states(facts, p, x))(params, jnp.asarray(pixels))
  assert len(ours) == len(out.hidden_states) == 6
  for i, (a, b) in enumerate(zip(ours, out.hidden_states)):
    np.testing.assert_allclose(np.asarray(a), b.numpy(), rtol=1e-4, atol=1e-4, err_msg=f"hidden state {i}")
  np.testing.assert_allclose(
    np.asarray(final_norm(facts, params, ours[-1])), out.last_hidden_state.numpy(), rtol=1e-4, atol=1e-4
  )


def test_bicubic_matrix_is_torch_interpolate():
  from p3sim_jax.tokenizer.dinov2 import bicubic_matrix

  x = np.random.default_rng(0).normal(0, 1, (1, 3, 5, 7)).astype(np.float32)
  want = torch.nn.functional.interpolate(torch.from_numpy(x), size=(9, 4), mode="bicubic", align_corners=False)
  got = np.einsum("yi,xj,bcij->bcyx", bicubic_matrix(5, 9), bicubic_matrix(7, 4), x)
  np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-5)


def test_dinov2_perceptual_distance_in_a_jitted_train_step(checkpoint):
  from p3sim_jax.parallel import make_mesh
  from p3sim_jax.tokenizer import HLQConfig, LossConfig
  from p3sim_jax.tokenizer.perceptual import load_feature_network, parse_perceptual
  from p3sim_jax.tokenizer.train import build_setup

  path, _ = checkpoint
  name, ckpt = parse_perceptual(f"dinov2:{path}")
  assert (name, ckpt) == ("dinov2", path) and parse_perceptual("lpips") == ("lpips_alexnet", "")
  params, distance = load_feature_network(name, ckpt)
  rng = np.random.default_rng(0)
  a = rng.uniform(-1, 1, (2, 32, 32, 3)).astype(np.float32)
  d = jax.jit(distance)(params, a, np.clip(a + rng.normal(0, 0.3, a.shape), -1, 1).astype(np.float32))
  assert d.shape == (2,) and np.all(np.asarray(d) > 0)
  assert float(jnp.max(jnp.abs(distance(params, a, a)))) < 1e-6
  with pytest.raises(FileNotFoundError, match="does not exist"):
    load_feature_network("dinov2", "/nonexistent/dinov2")
  with pytest.raises(ValueError, match="nothing is downloaded"):
    load_feature_network("dinov2", "")

  tiny = dict(encoder_widths=(8, 16, 16), encoder_hidden=16, decoder_grid_width=16, decoder_widths=(8, 8))
  cfg = HLQConfig(modality="rgb", coarse_hidden=8, compute_dtype="float32", **tiny)
  loss = LossConfig(perceptual_weight=0.1, perceptual_network="dinov2", perceptual_checkpoint=path)
  mesh = make_mesh(dict(data=1, fsdp=1, tensor=1), jax.devices()[:1])
  setup = build_setup(cfg, loss, mesh, distance_fn=distance)
  batch = {"x": (a + 1) / 2, "mask": np.ones((2, 32, 32, 1), np.float32)}
  _, terms = setup.train_step(setup.init_state(0), batch, params, np.float32(1e-3))
  assert bool(terms["finite"]) and float(terms["loss/perceptual"]) > 0


def test_shapes_without_weights_are_those_of_the_checkpoint(checkpoint):
  """experiments.plan compiles with build_abstract's shapes (a config.json or a published
  architecture, no weights): they must be what build loads."""
  from p3sim_jax.tokenizer.dinov2 import ARCHITECTURES, build, build_abstract, param_shapes

  path, _ = checkpoint
  params, _ = build(path)
  shapes, distance = build_abstract(path)
  assert {k: s.shape for k, s in shapes.items()} == {k: tuple(v.shape) for k, v in params.items()}
  rng = np.random.default_rng(1)
  a, b = (rng.uniform(-1, 1, (1, 32, 32, 3)).astype(np.float32) for _ in range(2))
  assert jax.eval_shape(distance, shapes, a, b).shape == (1,)
  small = build_abstract("small")[0]
  assert small["encoder.layer.11.mlp.fc1.weight"].shape == (1536, 384)
  assert small["embeddings.position_embeddings"].shape == (1, 1 + 37 * 37, 384)  # 518 px / 14
  assert param_shapes({**ARCHITECTURES["small"], "image_size": 518}) == {k: s.shape for k, s in small.items()}


def test_the_distance_with_remat_has_the_same_value_and_gradient(checkpoint):
  """The training distance recomputes each block in the backward pass and runs the target
  through the network on its own: its value and gradient are those of one plain joint pass."""
  from p3sim_jax.tokenizer.dinov2 import final_norm, hidden_states, load_dinov2, make_distance, to_pixels

  path, _ = checkpoint
  facts, params = load_dinov2(path)
  params = {k: jnp.asarray(v) for k, v in params.items()}
  rng = np.random.default_rng(2)
  x, y = (rng.uniform(-1, 1, (2, 32, 48, 3)).astype(np.float32) for _ in range(2))

  def joint(x):  # both images in one pass, every activation kept
    total = 0.0
    for s in hidden_states(facts, params, to_pixels(jnp.concatenate([x, y]), facts["patch"]))[-4:]:
      f = final_norm(facts, params, s)[:, 1:]
      fx, fy = jnp.split(f / (jnp.sqrt(jnp.sum(f * f, -1, keepdims=True)) + 1e-10), 2)
      total = total + jnp.mean(jnp.sum((fx - fy) ** 2, -1), axis=1)
    return jnp.sum(total)

  want = jax.jit(jax.value_and_grad(joint))(x)
  for remat in (False, True):
    got = jax.jit(jax.value_and_grad(lambda x, r=remat: jnp.sum(make_distance(facts, 4, remat=r)(params, x, y))))(x)
    np.testing.assert_allclose(float(got[0]), float(want[0]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(got[1]), np.asarray(want[1]), rtol=1e-4, atol=1e-7)
  assert float(jnp.max(jnp.abs(want[1]))) > 0
