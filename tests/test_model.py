"""Psi: parameter count, causality, KV-cache decoding, kernel and layout equivalences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from p3sim_jax.model import KVCache, Psi, PsiConfig, init_psi
from p3sim_jax.model.rotary import apply_rotary, rotary_tables
from tests.fixtures.psi import micro_batch, micro_cfg


@pytest.fixture(scope="module")
def model_and_batch():
  model = init_psi(micro_cfg(), seed=0)
  b = {k: jnp.asarray(v) for k, v in micro_batch().items()}
  return model, b


@pytest.fixture(scope="module")
def forward():
  @jax.jit
  def f(params, tokens, positions, modality):
    graph = nnx.graphdef(nnx.eval_shape(lambda: Psi(micro_cfg(), rngs=nnx.Rngs(0))))
    return nnx.merge(graph, params)(tokens, positions, modality)

  return f


def test_param_count_matches_module(model_and_batch):
  model, _ = model_and_batch
  n = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
  assert n == model.cfg.param_count()
  other = micro_cfg(mlp_type="gelu", num_kv_heads=2)
  abstract = nnx.eval_shape(lambda: Psi(other, rngs=nnx.Rngs(0)))
  assert other.param_count() == sum(x.size for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))


def test_logits_are_fp32_and_finite(model_and_batch, forward):
  model, b = model_and_batch
  out = forward(nnx.state(model, nnx.Param), b["tokens"], b["positions"], b["modality"])
  assert out.dtype == jnp.float32 and out.shape == (*b["tokens"].shape, model.cfg.vocab_size)
  assert np.isfinite(np.asarray(out)).all()


def test_causality_later_tokens_never_change_earlier_logits(model_and_batch, forward):
  model, b = model_and_batch
  params = nnx.state(model, nnx.Param)
  j = 17
  base = forward(params, b["tokens"], b["positions"], b["modality"])
  tok = b["tokens"].at[:, j].set((b["tokens"][:, j] + 5) % model.cfg.vocab_size)
  pos = b["positions"].at[:, j + 1 :].add(1)
  mod = b["modality"].at[:, j:].set(0)
  changed = forward(params, tok, pos, mod)
  np.testing.assert_array_equal(np.asarray(base[:, :j]), np.asarray(changed[:, :j]))
  assert np.abs(np.asarray(base[:, j:]) - np.asarray(changed[:, j:])).max() > 1e-3


def test_kv_cache_prefill_then_decode_matches_full_forward(model_and_batch):
  model, b = model_and_batch
  tok, pos, mod = b["tokens"], b["positions"], b["modality"]
  full = nnx.jit(lambda m, t, p, o: m(t, p, o))(model, tok, pos, mod)
  step = nnx.jit(lambda m, t, p, o, c, i: m(t, p, o, cache=c, cache_index=i))
  cache = model.init_cache(tok.shape[0], tok.shape[1])
  p = 20
  logits, cache = step(model, tok[:, :p], pos[:, :p], mod[:, :p], cache, 0)
  steps = [logits]
  for i in range(p, tok.shape[1]):  # one compiled decode step, reused
    lg, cache = step(model, tok[:, i : i + 1], pos[:, i : i + 1], mod[:, i : i + 1], cache, i)
    steps.append(lg)
  np.testing.assert_allclose(np.concatenate(steps, axis=1), np.asarray(full), atol=1e-4, rtol=0)


def _at(x, span):
  """x (B, L, ...) at each row's own positions span (B, W) -> (B, W, ...)."""
  return np.take_along_axis(x, span.reshape(*span.shape, *([1] * (x.ndim - 2))), 1)


@pytest.mark.parametrize("scan_layers", [True, False])
def test_cached_forward_with_a_position_per_row_equals_the_uncached_forward(model_and_batch, forward, scan_layers):
  """The sampler's use of the cache: rows hold different numbers of tokens, a prefill into an
  empty cache (the static 0) writes past some rows' ends, and each step feeds W = 2 tokens
  per row at the row's own position but advances rows by 1 or 2 (the rest is overwritten)."""
  model, b = model_and_batch
  params = nnx.state(model, nnx.Param)
  cfg = micro_cfg(scan_layers=scan_layers)
  graph = nnx.graphdef(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(1))))
  tok, pos, mod = b["tokens"], b["positions"], b["modality"]
  full = np.asarray(forward(params, tok, pos, mod))
  prefill = jax.jit(lambda p, t, q, o, c: nnx.merge(graph, p)(t, q, o, cache=c, cache_index=0))
  step = jax.jit(lambda p, t, q, o, c, i: nnx.merge(graph, p)(t, q, o, cache=c, cache_index=i))
  rows, w = tok.shape[0], 2
  index = np.array([3, 8, 12, 20])
  logits, cache = prefill(params, tok[:, :20], pos[:, :20], mod[:, :20], KVCache.init(cfg, rows, 40))
  np.testing.assert_allclose(np.asarray(logits), full[:, :20], atol=1e-4, rtol=0)
  advance = np.array([1, 2, 1, 2])
  for _ in range(5):
    span = index[:, None] + np.arange(w)[None, :]  # (B, W)
    at = [jnp.asarray(_at(np.asarray(x), span)) for x in (tok, pos, mod)]
    logits, cache = step(params, *at, cache, jnp.asarray(index, jnp.int32))
    want = _at(full, span)
    np.testing.assert_allclose(np.asarray(logits), want, atol=1e-4, rtol=0)
    index = index + advance


def test_unrolled_layers_cache_holds_what_the_scanned_layers_cache_holds(model_and_batch):
  """One buffer per layer (scan_layers False) against the stacked cache of the layer scan,
  after a prefill and a step with a write position per row; a cache of the other layout is refused."""
  model, b = model_and_batch
  params = nnx.state(model, nnx.Param)
  tok, pos, mod = b["tokens"], b["positions"], b["modality"]
  rows = tok.shape[0]
  index = jnp.asarray([3, 8, 12, 20], jnp.int32)
  caches = {}
  for scan in (True, False):
    cfg = micro_cfg(scan_layers=scan)
    graph = nnx.graphdef(nnx.eval_shape(lambda cfg=cfg: Psi(cfg, rngs=nnx.Rngs(1))))
    call = jax.jit(lambda p, t, q, o, c, i, g=graph: nnx.merge(g, p).hidden(t, q, o, c, i)[1])
    cache = call(params, tok[:, :20], pos[:, :20], mod[:, :20], KVCache.init(cfg, rows, 40), 0)
    caches[scan] = call(params, tok[:, 20:22], pos[:, 20:22], mod[:, 20:22], cache, index)
    other = KVCache.init(micro_cfg(scan_layers=not scan), rows, 40)
    with pytest.raises(ValueError, match="the layout init_cache gives"):
      call(params, tok[:, :2], pos[:, :2], mod[:, :2], other, index)
  assert caches[True].stacked and not caches[False].stacked
  for stacked, layers in ((caches[True].k, caches[False].k), (caches[True].v, caches[False].v)):
    assert isinstance(layers, tuple) and len(layers) == stacked.shape[0]
    # the scanned and the unrolled forward passes round differently (XLA fuses them apart)
    np.testing.assert_allclose(np.stack([np.asarray(x) for x in layers]), np.asarray(stacked), atol=1e-5, rtol=0)


@pytest.mark.parametrize("scan_layers", [True, False])
def test_kv_cache_write_then_layer_reads_back_the_new_tokens(scan_layers):
  """KVCache.write puts layer i's new tokens at each row's own index, layer(i) reads them
  back, in either layout; writes past the end are dropped and the rest stays as it was."""
  cfg = micro_cfg(scan_layers=scan_layers)
  rows, s, w = 3, 10, 2
  cache = KVCache.init(cfg, rows, s, jnp.float32)
  assert cache.stacked == scan_layers and cache.num_layers == cfg.num_layers
  keys = jax.random.split(jax.random.key(0), 2)
  shape = (cfg.num_layers, rows, w, cfg.kv_heads, cfg.head_dim)
  k_new, v_new = (jax.random.normal(k, shape) for k in keys)
  index = jnp.asarray([0, 4, s - 1], jnp.int32)  # the last row's second token falls past the end
  written = jax.jit(lambda c, k, v, i: c.write(k, v, i))(cache, k_new, v_new, index)
  assert jax.tree.structure(written) == jax.tree.structure(cache)
  for i in range(cfg.num_layers):
    layer = written.layer(i)
    assert layer.in_place == (not scan_layers) and layer.k.shape == (rows, cfg.kv_heads, s, cfg.head_dim)
    for new, got in ((k_new, layer.k), (v_new, layer.v)):
      expect = np.zeros(got.shape, np.float32)
      for r in range(rows):
        for j in range(w):
          if index[r] + j < s:
            expect[r, :, index[r] + j] = np.asarray(new[i, r, j])
      np.testing.assert_array_equal(np.asarray(got), expect)


def test_kv_cache_layer_writes_and_both_layouts_agree():
  """A layer's own buffer takes its write (the unrolled layout), a stacked cache's slice does
  not (the scan writes after the layers); with_layers rebuilds either layout, and both hold
  the same after the same writes, carried through a lax.scan as a pytree."""
  caches = {scan: KVCache.init(micro_cfg(scan_layers=scan), 2, 6, jnp.float32) for scan in (True, False)}
  cfg = micro_cfg()
  k_new = jnp.ones((2, 1, cfg.kv_heads, cfg.head_dim))
  index = jnp.asarray([1, 3], jnp.int32)
  stacked_slice = caches[True].layer(0)
  assert stacked_slice.write(k_new, k_new, index) is stacked_slice
  own = caches[False].layer(0).write(k_new, 2 * k_new, index)
  for r in range(2):
    np.testing.assert_array_equal(np.asarray(own.k[r, :, index[r]]), 1.0)
    np.testing.assert_array_equal(np.asarray(own.v[r, :, index[r]]), 2.0)
  assert float(own.k.sum()) == 2 * cfg.kv_heads * cfg.head_dim  # nothing else written

  def step(c, x):
    k = jnp.broadcast_to(x, (cfg.num_layers, 2, 1, cfg.kv_heads, cfg.head_dim))
    return c.write(k, -k, index + x.astype(jnp.int32)), None

  out = {scan: jax.lax.scan(step, c, jnp.arange(3.0))[0] for scan, c in caches.items()}
  for i in range(cfg.num_layers):
    for part in ("k", "v"):
      np.testing.assert_array_equal(
        np.asarray(getattr(out[True].layer(i), part)), np.asarray(getattr(out[False].layer(i), part))
      )
  rebuilt = out[True].with_layers([out[False].layer(i) for i in range(cfg.num_layers)])
  assert rebuilt.stacked
  np.testing.assert_array_equal(np.asarray(rebuilt.k), np.asarray(out[True].k))


def _loss_and_grads(model, b):
  def loss(m):
    return m(b["tokens"], b["positions"], b["modality"]).mean()

  return nnx.jit(nnx.value_and_grad(loss))(model)


@pytest.fixture(scope="module")
def reference_grads(model_and_batch):
  return _loss_and_grads(*model_and_batch)


@pytest.mark.parametrize(
  "variant", [dict(attention="chunked", attention_chunk=8), dict(scan_layers=False), dict(remat="save_projections")]
)
def test_variants_compute_the_same_function(model_and_batch, reference_grads, variant):
  model, b = model_and_batch
  params = nnx.state(model, nnx.Param)
  graph = nnx.graphdef(nnx.eval_shape(lambda: Psi(micro_cfg(**variant), rngs=nnx.Rngs(1))))
  ref_l, ref_g = reference_grads
  l, g = _loss_and_grads(nnx.merge(graph, params), b)
  np.testing.assert_allclose(l, ref_l, rtol=1e-5)
  for a, c in zip(jax.tree.leaves(ref_g), jax.tree.leaves(g)):
    np.testing.assert_allclose(np.asarray(c), np.asarray(a), atol=1e-6, rtol=1e-4)


def test_cpu_fused_qkv_projection_equals_three_projections(model_and_batch, reference_grads, monkeypatch):
  """On CPU q, k, v come from one concatenated projection; the separate projections that
  other backends use give the same loss and gradients (the reference here ran fused)."""
  from p3sim_jax.kernels import backend

  real = backend.platform
  monkeypatch.setattr(backend, "platform", lambda mesh=None: "not-cpu" if real(mesh) == "cpu" else real(mesh))
  model, b = model_and_batch
  params = nnx.state(model, nnx.Param)
  graph = nnx.graphdef(nnx.eval_shape(lambda: Psi(micro_cfg(), rngs=nnx.Rngs(1))))
  ref_l, ref_g = reference_grads
  l, g = _loss_and_grads(nnx.merge(graph, params), b)
  np.testing.assert_allclose(l, ref_l, rtol=1e-5)
  for a, c in zip(jax.tree.leaves(ref_g), jax.tree.leaves(g)):
    np.testing.assert_allclose(np.asarray(c), np.asarray(a), atol=1e-6, rtol=1e-4)


def test_splash_kernel_matches_xla_in_interpret_mode():
  from p3sim_jax.kernels.attention import _splash_attention, _xla_attention

  k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
  q, k, v = (jax.random.normal(kk, (1, 256, 2, 64), jnp.float32) for kk in (k1, k2, k3))
  ref = _xla_attention(q, k, v)
  out = _splash_attention(q, k, v, block=128)
  np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=2e-3)


def test_rotary_scores_depend_only_on_coordinate_differences():
  cfg = micro_cfg()
  rng = np.random.default_rng(0)
  q = jnp.asarray(rng.normal(size=(1, 6, 1, cfg.head_dim)), jnp.float32)
  k = jnp.asarray(rng.normal(size=(1, 6, 1, cfg.head_dim)), jnp.float32)
  pos = jnp.asarray(rng.integers(0, 8, size=(1, 6, 4)))

  def scores(p):
    a = rotary_tables(p, cfg.sections, cfg.rope_theta)
    return jnp.einsum("bqhd,bkhd->bqk", apply_rotary(q, a), apply_rotary(k, a))

  shifted = pos + jnp.asarray([3, -2, 1, 5])
  np.testing.assert_allclose(scores(shifted), scores(pos), atol=1e-4)
  moved = pos.at[0, 2, 1].add(1)  # one token moves along y only
  assert np.abs(np.asarray(scores(moved) - scores(pos))).max() > 1e-3


def test_invalid_inputs_and_configs_raise_clear_errors(model_and_batch):
  model, b = model_and_batch
  with pytest.raises(ValueError, match="positions must be"):
    model(b["tokens"], b["positions"][..., :3], b["modality"])
  with pytest.raises(TypeError, match="integer"):
    model(b["tokens"].astype(jnp.float32), b["positions"], b["modality"])
  with pytest.raises(ValueError, match="rope_sections"):
    PsiConfig(**{**micro_cfg().__dict__, "rope_sections": (2, 2, 2, 4)})
  with pytest.raises(ValueError, match="num_kv_heads"):
    micro_cfg(num_kv_heads=3)


def test_swiglu_custom_vjp_matches_autodiff_of_the_formula():
  from p3sim_jax.model.layers import swiglu

  k1, k2 = jax.random.split(jax.random.key(3))
  h = (3.0 * jax.random.normal(k1, (2, 5, 2, 24), jnp.float32)).astype(jnp.bfloat16)
  dy = jax.random.normal(k2, (2, 5, 24), jnp.float32).astype(jnp.bfloat16)

  def formula(h):
    hf = h.astype(jnp.float32)
    return jax.nn.silu(hf[..., 0, :]) * hf[..., 1, :]

  y, vjp = jax.vjp(swiglu, h)
  (dh,) = vjp(dy)
  y_ref, vjp_ref = jax.vjp(formula, h.astype(jnp.float32))
  (dh_ref,) = vjp_ref(dy.astype(jnp.float32))
  assert y.dtype == dh.dtype == jnp.bfloat16 and dh.shape == h.shape
  # One bf16 rounding of the result on each side (relative 2^-8).
  np.testing.assert_allclose(np.asarray(y, np.float32), y_ref, rtol=8e-3, atol=1e-2)
  np.testing.assert_allclose(np.asarray(dh, np.float32), dh_ref, rtol=8e-3, atol=1e-2)
