"""p3sim_jax.kernels: the backend picker and the attention kernels against the plain maths
they replace (the GPU cuDNN path through its XLA twin on CPU). The CPU q/k/v projection is
tested in test_model.py, the matmul VJP in test_matmul.py, blockwise attention in
test_blockwise_attention.py."""

import logging
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh

from p3sim_jax.kernels import attention as attn_lib
from p3sim_jax.kernels import backend
from p3sim_jax.parallel import logical

B, L, H, KV, HD = 2, 32, 4, 2, 16


def _fake_mesh(platform: str):
  return types.SimpleNamespace(devices=np.array([types.SimpleNamespace(platform=platform)]))


@pytest.fixture
def on_platform(monkeypatch):
  """Make the picker answer `name` (the kernels ask only it)."""

  def set_platform(name):
    monkeypatch.setattr(backend, "platform", lambda mesh=None: name)

  return set_platform


def test_platform_comes_from_the_mesh_else_the_active_rules_else_the_default_backend():
  assert backend.platform() == jax.default_backend()
  assert backend.platform(_fake_mesh("tpu")) == "tpu"
  with logical.axis_rules(_fake_mesh("gpu"), [("batch", None)]):
    assert backend.platform() == "gpu"  # e.g. an abstract TPU topology's mesh on a CPU host
    assert backend.platform(_fake_mesh("tpu")) == "tpu"  # an explicit mesh wins
  real = Mesh(np.array(jax.devices()[:1]), ("data",))
  assert backend.platform(real) == jax.devices()[0].platform


def _attn_inputs(dtype=jnp.bfloat16, hd=HD):
  ks = jax.random.split(jax.random.key(1), 3)
  q = jax.random.normal(ks[0], (B, L, H, hd), jnp.float32).astype(dtype)
  k = jax.random.normal(ks[1], (B, L, KV, hd), jnp.float32).astype(dtype)
  v = jax.random.normal(ks[2], (B, L, KV, hd), jnp.float32).astype(dtype)
  return q, k, v


def _run(q, k, v, impl):
  return attn_lib.causal_attention(q, k, v, impl, chunk=8, splash_block=128)


def test_the_gpu_paths_call_run_by_xla_equals_the_xla_attention_path():
  """The cuDNN path's exact call (causal, bf16, grouped-query heads) with implementation="xla"."""
  q, k, v = _attn_inputs()
  fused = attn_lib.fused_attention(q, k, v, "xla")
  ours = _run(q, k, v, "xla")
  assert fused.dtype == ours.dtype == jnp.bfloat16 and fused.shape == (B, L, H, HD)
  np.testing.assert_array_equal(np.asarray(fused, np.float32), np.asarray(ours, np.float32))
  # and both are causal softmax attention: the float32 maths, to bf16 accuracy
  qf, kf, vf = (t.astype(jnp.float32) for t in (q, k, v))
  rep = H // KV
  s = jnp.einsum("bqhd,bkhd->bhqk", qf, jnp.repeat(kf, rep, 2)) / np.sqrt(HD)
  s = jnp.where(jnp.tril(jnp.ones((L, L), bool)), s, -jnp.inf)
  want = jnp.einsum("bhqk,bkhd->bqhd", jax.nn.softmax(s, -1), jnp.repeat(vf, rep, 2))
  np.testing.assert_allclose(np.asarray(ours, np.float32), np.asarray(want), atol=3e-2)


def test_auto_picks_the_kernel_of_each_platform(on_platform):
  for platform, kernel in (("cpu", "blockwise"), ("tpu", "splash"), ("gpu", "cudnn"), ("rocm-or-other", "chunked")):
    on_platform(platform)
    assert attn_lib.kernel_for("auto") == kernel
    assert attn_lib.kernel_for("xla") == "xla"


@pytest.mark.parametrize(
  "platform,dtype,reason",
  [
    ("cpu", jnp.bfloat16, "not a GPU"),
    ("gpu", jnp.float32, "compute dtype float32"),
    ("gpu", jnp.bfloat16, "Error"),  # a GPU as far as the picker knows, but no cuDNN here: jax raises
  ],
)
def test_cudnn_falls_back_to_chunked_where_unsupported_and_says_so_once(on_platform, caplog, platform, dtype, reason):
  q, k, v = _attn_inputs(dtype)
  on_platform(platform)
  attn_lib._log_fallback_once.cache_clear()
  with caplog.at_level(logging.WARNING):
    out = _run(q, k, v, "cudnn")
    again = _run(q, k, v, "auto" if platform == "gpu" else "cudnn")
  lines = [r.getMessage() for r in caplog.records if "falls back" in r.getMessage()]
  assert len(lines) == 1 and reason in lines[0], lines
  chunked = _run(q, k, v, "chunked")
  np.testing.assert_array_equal(np.asarray(out, np.float32), np.asarray(chunked, np.float32))
  np.testing.assert_array_equal(np.asarray(again, np.float32), np.asarray(chunked, np.float32))


def test_every_kernel_computes_the_xla_paths_function():
  q, k, v = _attn_inputs(jnp.float32)
  ref = _run(q, k, v, "xla")
  for impl in ("chunked", "blockwise"):
    np.testing.assert_allclose(np.asarray(_run(q, k, v, impl)), np.asarray(ref), atol=1e-5, err_msg=impl)
  with pytest.raises(ValueError, match="unknown attention kernel"):
    _run(q, k, v, "flash")


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_cached_attention_ignores_the_new_tokens_written_into_the_cache_at_the_index(dtype):
  """Psi's unrolled layers write the new tokens' keys/values into the cache before they attend over it
  (in place); the attention takes the new keys from its arguments and the cache only below each
  row's index, so it computes exactly what it computes over the cache without them."""
  from p3sim_jax.kernels import cache_dtype, cached_attention
  from p3sim_jax.model.kv_cache import LayerCache

  b, w, h, kv, hd, s = 3, 2, 4, 2, 16, 24
  keys = jax.random.split(jax.random.key(3), 5)
  q = jax.random.normal(keys[0], (b, w, h, hd)).astype(dtype)
  k_new, v_new = (jax.random.normal(k, (b, w, kv, hd)).astype(dtype) for k in keys[1:3])
  cdt = cache_dtype(dtype)
  k_cache, v_cache = (jax.random.normal(k, (b, kv, s, hd)).astype(cdt) for k in keys[3:])
  index = jnp.asarray([0, 7, s - 1], jnp.int32)  # the last row's second new token falls past the end
  before = jax.jit(cached_attention)(q, k_new, v_new, k_cache, v_cache, index)
  written = LayerCache(k_cache, v_cache, in_place=True).write(k_new, v_new, index)
  k_written, v_written = written.k, written.v
  after = jax.jit(cached_attention)(q, k_new, v_new, k_written, v_written, index)
  np.testing.assert_array_equal(np.asarray(after), np.asarray(before))
  # and the write put every new token where the row's index says (the one past the end dropped)
  for r in range(b):
    for j in range(w):
      if index[r] + j < s:
        np.testing.assert_array_equal(np.asarray(k_written[r, :, index[r] + j]), np.asarray(k_new[r, j]).astype(cdt))
  np.testing.assert_array_equal(np.asarray(k_written[2, :, : s - 1]), np.asarray(k_cache[2, :, : s - 1]))
