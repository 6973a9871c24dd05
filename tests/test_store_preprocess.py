"""Token store and preprocessing: contents, resume, killed writes, bad clips, shards, mismatches."""

import json
import os

import numpy as np
import pytest

from data_pipeline import clip_format
from data_pipeline.preprocess import BadClipError, fit_clip, preprocess
from data_pipeline.random_clips import write_random_clips
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.token_store import StoreError, TokenStore
from tests.fixtures.data import tiny_config


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
  d = tmp_path_factory.mktemp("clips")
  write_random_clips(str(d), 4)
  return str(d)


@pytest.fixture(scope="module")
def cfg():
  return tiny_config()


def test_store_holds_the_codec_codes(clips, cfg, tmp_path):
  codecs = reference_codecs(cfg.sequence)
  s = preprocess(clips, str(tmp_path / "store"), codecs, cfg.sequence)
  assert s.written == 4 and s.index_written and s.frames == 5 + 6 + 7 + 5
  store = TokenStore(str(tmp_path / "store"))
  assert len(store) == 4 and list(store.frames) == [5, 6, 7, 5]
  assert store.modalities["rgb"]["codec"] == codecs["rgb"].identity and store.modalities["rgb"]["dtype"] == "uint16"
  clip = clip_format.load_clip(os.path.join(clips, "clip_002"))
  arrays = fit_clip(clip, 64)
  rgb, depth, flow = store.read([("rgb", 2, range(7)), ("depth", 2, [0, 6]), ("flow", 2, [1, 5])])
  np.testing.assert_array_equal(rgb, codecs["rgb"].encode(arrays["rgb"]))
  np.testing.assert_array_equal(depth, codecs["depth"].encode(arrays["depth"][[0, 6], ..., None]))
  np.testing.assert_array_equal(flow, codecs["flow"].encode(arrays["flow"][[1, 5]]))
  # far-apart frames take the index-array path
  far = store.read([("rgb", 2, [0, 6])])[0]
  np.testing.assert_array_equal(far, rgb[[0, 6]])


def test_resume_skips_complete_and_redoes_unmarked(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  codecs = reference_codecs(cfg.sequence)
  first = preprocess(clips, out, codecs, cfg.sequence, shard=(0, 2))  # clips 0 and 2
  assert first.written == 2 and not first.index_written
  with pytest.raises(StoreError, match="no index.json"):
    TokenStore(out)
  # A run killed after writing clip 1's arrays but before its completion marker:
  os.remove(os.path.join(out, "complete", "000000000.json"))
  again = preprocess(clips, out, codecs, cfg.sequence)
  assert again.skipped_complete == 1 and again.written == 3 and again.index_written
  assert len(TokenStore(out)) == 4
  assert preprocess(clips, out, codecs, cfg.sequence).written == 0


def test_shards_write_disjoint_clips(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  codecs = reference_codecs(cfg.sequence)
  a = preprocess(clips, out, codecs, cfg.sequence, shard=(0, 2))
  b = preprocess(clips, out, codecs, cfg.sequence, shard=(1, 2))
  assert (a.written, b.written, a.index_written, b.index_written) == (2, 2, False, True)
  done = sorted(os.listdir(os.path.join(out, "complete")))
  assert [json.load(open(os.path.join(out, "complete", f)))["name"] for f in done] == [
    "clip_000",
    "clip_001",
    "clip_002",
    "clip_003",
  ]


def test_bad_clip_stops_with_its_name_or_is_counted(cfg, tmp_path):
  root = tmp_path / "clips"
  write_random_clips(str(root), 3)
  (root / "clip_001" / "rgb.npy").write_bytes(b"garbage")
  codecs = reference_codecs(cfg.sequence)
  with pytest.raises(BadClipError, match="clip_001"):
    preprocess(str(root), str(tmp_path / "s1"), codecs, cfg.sequence)
  s = preprocess(str(root), str(tmp_path / "s2"), codecs, cfg.sequence, skip_bad=True)
  assert s.bad == ["clip_001"] and s.written == 2 and s.index_written
  store = TokenStore(str(tmp_path / "s2"))
  assert store.names == ["clip_000", "clip_002"] and store.index["bad_clips"] == ["clip_001"]


def test_mismatched_store_or_codec_fails_clearly(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  codecs = reference_codecs(cfg.sequence)
  preprocess(clips, out, codecs, cfg.sequence, shard=(0, 4))
  other = tiny_config()
  other.sequence.modalities.rgb.codebook_size = 512
  with pytest.raises(ValueError, match="rgb codec has 4 codes x 1000"):
    preprocess(clips, out, codecs, other.sequence)
  with pytest.raises(StoreError, match="modalities"):
    preprocess(clips, out, reference_codecs(other.sequence), other.sequence)


def test_fit_clip_resizes_and_scales_flow():
  clip = clip_format.Clip(
    rgb=np.random.rand(2, 48, 64, 3).astype(np.float32),
    K=np.eye(3),
    poses=np.tile(np.eye(4), (2, 1, 1)),
    depth=np.ones((2, 48, 64), np.float32),
    flow=np.full((1, 48, 64, 2), 3.0, np.float32),
    flow_valid=np.ones((1, 48, 64), bool),
  )
  out = fit_clip(clip, 32)
  assert out["rgb"].shape == (2, 32, 32, 3) and out["depth"].shape == (2, 32, 32)
  np.testing.assert_allclose(out["flow"], 3.0 * 32 / 48)


def test_reference_codec_protocol():
  from data_pipeline.reference_codec import ReferenceCodec

  rng = np.random.default_rng(0)
  for m, c, n in [("rgb", 3, 4), ("depth", 1, 2), ("flow", 2, 2)]:
    codec = ReferenceCodec(m, n, 1000)
    x = rng.random((2, 32, 48, c)).astype(np.float32) * (1 if m == "rgb" else 5)
    codes = codec.encode(x)
    assert codes.shape == (2, 2, 3, n) and codes.dtype == np.int32
    assert codes.min() >= 0 and codes.max() < 1000
    np.testing.assert_array_equal(codec.encode(codec.decode(codes)), codes)  # a fixed point
    flat = np.full((1, 16, 16, c), 0.5, np.float32)
    # constant patches come back within half a quantisation step (in the codec's [0, 1] space)
    np.testing.assert_allclose(
      codec._to_unit(codec.decode(codec.encode(flat))), codec._to_unit(flat), atol=0.5 / (codec.levels - 1) + 1e-4
    )
    assert codec.decode_coarse(codes).shape == x.shape
  with pytest.raises(ValueError, match="multiples of 16"):
    ReferenceCodec("rgb", 4, 1000).encode(np.zeros((1, 20, 16, 3), np.float32))
  with pytest.raises(ValueError, match="non-finite"):
    ReferenceCodec("rgb", 4, 1000).encode(np.full((1, 16, 16, 3), np.nan, np.float32))
