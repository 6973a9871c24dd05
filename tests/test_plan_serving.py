"""The serving plan's arithmetic (experiments.plan_serving) on a micro Psi, compiled for CPU
devices (the libtpu topology compile of the 7B is the entry point's job, not a test's)."""

import jax
import numpy as np
import pytest
from flax import nnx

from experiments import plan_serving
from p3sim_jax.kernels.cached_attention import cache_dtype
from p3sim_jax.model import Psi
from tests.fixtures.psi import micro_cfg

CONTEXT, QUERY, BUCKET = 256, 64, 32


@pytest.fixture(scope="module")
def cases():
  cfg = micro_cfg(compute_dtype="bfloat16")
  graphdef = nnx.split(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(0))))[0]
  mesh = plan_serving.serving_mesh(jax.devices()[:4], "tensor")
  out = {}
  for s, hbm in ((1, 2**30), (8, 1000)):
    out[s] = plan_serving.plan_case(
      cfg,
      graphdef,
      mesh,
      num_samples=s,
      context=CONTEXT,
      query_tokens=QUERY,
      value_width=16,
      prefill_chunk=128,
      length_bucket=BUCKET,
      hbm_bytes=hbm,
      hbm_bandwidth=1e9,
    )
  return cfg, mesh, out


def test_kv_cache_bytes_are_the_cache_shape_per_chip(cases):
  cfg, mesh, out = cases
  itemsize = np.dtype(cache_dtype(cfg.dtype)).itemsize  # f32 on CPU
  for s, r in out.items():
    kv_per_chip = cfg.kv_heads // mesh.shape["tensor"]  # kv heads split over the tensor axis
    expected = 2 * cfg.num_layers * s * kv_per_chip * CONTEXT * cfg.head_dim * itemsize
    assert r["kv_cache_bytes"] == expected
  assert out[8]["kv_cache_bytes"] == 8 * out[1]["kv_cache_bytes"]


def test_weights_and_cache_are_what_the_compiled_decode_step_takes(cases):
  _, _, out = cases
  for r in out.values():
    # arguments: parameters + cache + the step's small arrays, keys and settings
    rest = r["decode"]["arguments"] - r["weights_bytes"] - r["kv_cache_bytes"]
    assert 0 <= rest < 4096
    assert r["decode"]["aliased"] >= r["kv_cache_bytes"]  # the cache is donated and updated in place
    assert r["prefill"]["outputs"] >= r["kv_cache_bytes"]
    assert r["weights_plus_kv_gib"] == round((r["weights_bytes"] + r["kv_cache_bytes"]) / 2**30, 3)


def test_decode_lower_bound_and_fit(cases):
  _, _, out = cases
  for r in out.values():
    assert r["decode_read_bytes"] == r["decode_weight_read_bytes"] + r["kv_cache_bytes"]
    # tensor layout: a chip reads only its own shards, and no table of token embeddings
    assert 0 < r["decode_weight_read_bytes"] < r["weights_bytes"]
    assert r["decode_step_lower_bound_s"] == pytest.approx(r["decode_read_bytes"] / 1e9)
    scratch = max(r[p]["temporaries"] + r[p]["code"] for p in ("prefill", "decode"))
    assert r["peak_bytes"] == r["weights_bytes"] + r["kv_cache_bytes"] + scratch
    # nothing resident left out (but the step's few KB of arrays)
    assert r["peak_bytes"] >= max(r["prefill"]["total"], r["decode"]["total"]) - 65536
    assert r["fits_hbm"] == (r["peak_bytes"] <= r["hbm_bytes"])
  assert out[1]["fits_hbm"] and not out[8]["fits_hbm"]  # 1 GiB fits, 1000 bytes does not
  assert out[1]["prefill_tokens"] == CONTEXT - QUERY and out[1]["cache_len"] == CONTEXT


def test_markdown_table_has_a_row_per_case(cases):
  _, _, out = cases
  rows = [dict(r, slice="cpu") for r in out.values()]
  table = plan_serving.markdown_table(rows).splitlines()
  assert len(table) == 2 + len(rows)
  assert table[3].startswith("| cpu (4 chips) | 8 | 256 |") and "| no |" in table[3]


def test_prefill_chunking_follows_the_sampler():
  assert plan_serving.prefill_chunking(2816, 4096, 128) == (2816, 2816)
  assert plan_serving.prefill_chunking(6912, 4096, 128) == (6912, 3456)
  assert plan_serving.prefill_chunking(700, 256, 128) == (768, 256)


def test_bad_input():
  with pytest.raises(ValueError, match="layout"):
    plan_serving.serving_mesh(jax.devices()[:1], "pipeline")
  cfg = micro_cfg()
  graphdef = nnx.split(nnx.eval_shape(lambda: Psi(cfg, rngs=nnx.Rngs(0))))[0]
  mesh = plan_serving.serving_mesh(jax.devices()[:1], "tensor")
  with pytest.raises(ValueError, match="query_tokens"):
    plan_serving.plan_case(
      cfg, graphdef, mesh, num_samples=1, context=64, query_tokens=64, value_width=16, hbm_bytes=2**30
    )
