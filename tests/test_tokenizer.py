"""HLQ: wavelet, exact patch locality, non-local decoder, codec API, bad input, save/load."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from p3sim_jax.tokenizer import Codec, CodecError, haar_dwt, haar_idwt, load_codec, save_codec
from p3sim_jax.tokenizer.modality import from_model, to_model
from tests.fixtures.tiny_codec import numpy_params, tiny


@pytest.fixture(scope="module")
def rgb_codec():
  cfg = tiny("rgb")
  return Codec(cfg, numpy_params(cfg))


@pytest.fixture(scope="module")
def image():
  return np.random.default_rng(0).random((1, 48, 64, 3)).astype(np.float32)


def test_haar_is_exactly_invertible_orthonormal_and_local():
  x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 32, 48, 3)), jnp.float32)
  y = jax.jit(haar_dwt)(x)
  assert y.shape == (2, 16, 24, 12)
  np.testing.assert_allclose(np.asarray(jax.jit(haar_idwt)(y)), np.asarray(x), atol=1e-6)
  np.testing.assert_allclose(float(jnp.sum(y**2)), float(jnp.sum(x**2)), rtol=1e-5)
  # A constant image has energy only in LL (= 2 * value), the detail bands are 0.
  c = haar_dwt(jnp.full((1, 4, 4, 1), 0.5))
  np.testing.assert_allclose(np.asarray(c[..., 0]), 1.0)
  np.testing.assert_allclose(np.asarray(c[..., 1:]), 0.0)
  # Each coefficient depends on its own 2x2 block only.
  x2 = x.at[:, 5, 7].add(1.0)
  changed = np.argwhere(np.any(np.asarray(jax.jit(haar_dwt)(x2)) != np.asarray(y), axis=-1))
  assert {tuple(r[1:]) for r in changed} == {(2, 3)}


def test_codec_shapes_and_ranges(rgb_codec, image):
  codes = rgb_codec.encode(image)
  assert codes.shape == (1, 3, 4, 4) and codes.dtype == jnp.int32
  assert 0 <= int(codes.min()) and int(codes.max()) < rgb_codec.codebook_size == 64000
  assert rgb_codec.decode(codes).shape == image.shape
  assert rgb_codec.decode_coarse(codes).shape == image.shape
  out = np.asarray(rgb_codec.decode(codes))
  assert out.min() >= 0 and out.max() <= 1


def test_encoder_is_exactly_patch_local(rgb_codec, image):
  base = np.asarray(rgb_codec.encode(image))
  edited = image.copy()
  edited[0, 16:32, 32:48] = 1.0 - edited[0, 16:32, 32:48]  # patch (row 1, col 2)
  edited[0, 17, 40] = 0.0
  after = np.asarray(rgb_codec.encode(edited))
  changed = np.any(after != base, axis=-1)[0]
  assert changed[1, 2], "the edited patch's codes must change"
  changed[1, 2] = False
  assert not changed.any(), f"codes changed outside the edited patch: {np.argwhere(changed)}"
  # A one-pixel edit on a patch border stays in its own patch too.
  edited = image.copy()
  edited[0, 15, 15] = 1.0 - edited[0, 15, 15]
  changed = np.any(np.asarray(rgb_codec.encode(edited)) != base, axis=-1)[0]
  assert set(map(tuple, np.argwhere(changed))) <= {(0, 0)}


def test_decoder_is_non_local(rgb_codec, image):
  codes = np.asarray(rgb_codec.encode(image))
  edited = codes.copy()
  edited[0, 1, 1] = (edited[0, 1, 1] + 12345) % rgb_codec.codebook_size
  diff = np.any(np.asarray(rgb_codec.decode(edited)) != np.asarray(rgb_codec.decode(codes)), -1)[0]
  assert diff[16:32, 16:32].any()
  outside = diff.copy()
  outside[16:32, 16:32] = False
  assert outside[:, 32:48].any() or outside[:16].any(), "the decoder should see neighbouring codes"


def test_bad_input_errors(rgb_codec, image):
  with pytest.raises(CodecError, match="multiples of the patch 16"):
    rgb_codec.encode(image[:, :40])
  with pytest.raises(CodecError, match="expected 3 channel"):
    rgb_codec.encode(image[..., :2])
  with pytest.raises(CodecError, match=r"expected \(B, H, W, 3\)"):
    rgb_codec.encode(image[0])
  bad = image.copy()
  bad[0, 3, 3, 1] = np.nan
  with pytest.raises(CodecError, match="NaN"):
    rgb_codec.encode(bad)
  codes = np.zeros((1, 3, 4, 4), np.int32)
  with pytest.raises(CodecError, match=r"\[0, 64000\)"):
    rgb_codec.decode(codes + 64000)
  with pytest.raises(CodecError, match="integers"):
    rgb_codec.decode(codes.astype(np.float32))
  with pytest.raises(CodecError, match="4\\) codes"):
    rgb_codec.decode(codes[..., :2])


def test_depth_units_and_missing_values():
  cfg = tiny("depth")
  z = jnp.asarray([[[[1.0], [3.0]], [[0.0], [jnp.inf]]]])
  d = (to_model(cfg, z) + 1) / 2
  np.testing.assert_allclose(np.asarray(d).ravel(), [0.6, 0.2, 0.0, 0.0], atol=1e-6)
  np.testing.assert_allclose(np.asarray(from_model(cfg, to_model(cfg, z))).ravel(), [1, 3, 0, 0], rtol=1e-5)
  codec = Codec(cfg, numpy_params(cfg))
  x = np.full((1, 16, 16, 1), 2.0, np.float32)
  x[0, 0, 0], x[0, 0, 1], x[0, 0, 2] = 0.0, np.inf, np.nan  # no measurement (docs/validity.md): accepted
  assert codec.encode(x).shape == (1, 1, 1, 2)
  for bad in (-1.0, -np.inf):
    x[0, 0, 3] = bad
    with pytest.raises(CodecError, match="negative values.*use 0, NaN or \\+inf"):
      codec.encode(x)
  f = jnp.asarray(np.random.default_rng(0).normal(0, 5, (1, 16, 32, 2)), jnp.float32)
  fcfg = tiny("flow")
  np.testing.assert_allclose(np.asarray(from_model(fcfg, to_model(fcfg, f))), np.asarray(f), rtol=1e-5)
  np.testing.assert_allclose(np.asarray(to_model(fcfg, f))[..., 0], np.asarray(f)[..., 0] / (0.125 * 32), rtol=1e-6)


def test_save_load_identity_and_mismatch(tmp_path, rgb_codec, image):
  path = str(tmp_path / "codec")
  ident = save_codec(path, rgb_codec.config, rgb_codec.params, meta={"note": "test"})
  assert ident == rgb_codec.identity and ident.startswith("hlq-rgb-p16-c4-L8-8-8-5-5-5-")
  loaded = load_codec(path)
  assert loaded.identity == ident and loaded.meta == {"note": "test"}
  np.testing.assert_array_equal(np.asarray(loaded.encode(image)), np.asarray(rgb_codec.encode(image)))
  assert sorted(os.listdir(tmp_path)) == ["codec"]  # no temp dirs left
  other = dataclasses.replace(rgb_codec.config, n_codes=2)
  with pytest.raises(CodecError, match="n_codes: checkpoint 4 vs expected 2"):
    load_codec(path, expect=other)
  # A config edited behind the weights' back: the error names the parameter and shapes.
  with open(os.path.join(path, "codec.json")) as f:
    info = json.load(f)
  info["config"]["encoder_hidden"] = 32
  with open(os.path.join(path, "codec.json"), "w") as f:
    json.dump(info, f)
  with pytest.raises(CodecError, match="encoder/hidden/kernel: config wants"):
    load_codec(path)
  # Different weights give a different identity.
  flat = nnx.to_flat_state(rgb_codec.params)
  (path0, var0), rest = flat[0], list(flat)[1:]
  changed = nnx.from_flat_state([(path0, var0.replace(var0.get_value() + 1e-3))] + rest)
  assert Codec(rgb_codec.config, changed).identity != ident
  with pytest.raises(CodecError, match="not a codec directory"):
    load_codec(str(tmp_path))
