"""Ray Data preprocessing (local runner): the same store as the loop, idempotent, resumable, bad clips named."""

import dataclasses
import functools
import json
import os

import numpy as np
import pytest

from data_pipeline import clip_format
from data_pipeline.preprocess import preprocess
from data_pipeline.random_clips import write_random_clips
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.token_store import TokenStore, _Kv, store_url
from tests.fixtures.data import tiny_config

ray = pytest.importorskip("ray")
from data_pipeline.distributed.ray_preprocess import SUMMARY_KEY, EncodeClips, preprocess_ray  # noqa: E402

CFG = tiny_config()
# Workers unpickle the factory by reference: it must live in an importable module.
codecs = functools.partial(reference_codecs, CFG.sequence)


@pytest.fixture(scope="module")
def local_ray():
  ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=128 << 20)
  yield
  ray.shutdown()


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("clips"))
  write_random_clips(d, 6)
  return d


def _all_codes(path):
  store = TokenStore(path)
  return {
    (m, n): store.read([(m, i, range(int(store.frames[i]) - (m == "flow")))])[0]
    for i, n in enumerate(store.names)
    for m in store.modalities
  }


def test_ray_finishes_a_partial_store_exactly_as_the_loop_writes_it(local_ray, clips, tmp_path):
  loop = preprocess(clips, str(tmp_path / "loop"), codecs(), CFG.sequence)
  out = str(tmp_path / "ray")
  first = preprocess(clips, out, codecs(), CFG.sequence, shard=(0, 3))  # rows 0 and 3, like a killed run
  assert first.written == 2 and not first.index_written
  s = preprocess_ray(clips, out, codecs, CFG.sequence, workers=2, clips_per_batch=2)
  assert s.skipped_complete == 2 and s.written == 4 and s.index_written and not s.bad
  assert s.frames + first.frames == loop.frames
  a, b = _all_codes(str(tmp_path / "loop")), _all_codes(out)
  assert a.keys() == b.keys()
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  summary = _Kv(store_url(out)).read_json(SUMMARY_KEY)
  assert summary["written"] == 4 and summary["engine"] == "ray" and summary["clips_per_s"] > 0
  again = preprocess_ray(clips, out, codecs, CFG.sequence, workers=2)
  assert again.written == 0 and again.skipped_complete == 6 and len(TokenStore(out)) == 6


def test_a_re_executed_bundle_writes_nothing_twice(clips, tmp_path):
  """What Ray does after losing a worker: the same batch again, on a fresh actor."""
  from data_pipeline.preprocess import _max_frames, store_plan

  paths = clip_format.list_clips(clips)
  names = [os.path.basename(p) for p in paths]
  out = str(tmp_path / "store")
  plan = store_plan(names, codecs(), CFG.sequence, _max_frames(paths))
  opts = {"image_size": 64, "max_frames": plan["max_frames"], "batch": 16, "flow_gaps": 1}
  batch = {"row": np.array([1, 2]), "path": np.array(paths[1:3]), "name": np.array(names[1:3])}
  first = EncodeClips(codecs, out, plan, opts)(batch)
  marker = os.path.join(out, "complete", "000000002.json")
  stamp = os.path.getmtime(marker)
  shard = os.path.join(out, "codes", "rgb")
  sizes = {f: os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(shard) for f in fs}
  second = EncodeClips(codecs, out, plan, opts)(batch)
  assert list(first["status"]) == ["written", "written"] and list(second["status"]) == ["skipped", "skipped"]
  assert os.path.getmtime(marker) == stamp
  assert sizes == {f: os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(shard) for f in fs}


def test_bad_clips_are_named_and_kept_out(local_ray, clips, tmp_path):
  import shutil

  d = str(tmp_path / "clips")
  shutil.copytree(clips, d)
  open(os.path.join(d, "clip_004", "rgb.npy"), "wb").write(b"\x93NUMPY garbage")
  out = str(tmp_path / "store")
  # (without skip_bad the same run ends in BadClipError naming clip_004; one Ray run here keeps the test short)
  s = preprocess_ray(d, out, codecs, CFG.sequence, workers=2, skip_bad=True)
  assert s.bad == ["clip_004"] and "rgb" in s.bad_reasons["clip_004"] and s.index_written
  store = TokenStore(out)
  assert len(store) == 5 and "clip_004" not in store.names and store.index["bad_clips"] == ["clip_004"]
  with open(os.path.join(out, SUMMARY_KEY)) as f:
    assert json.load(f)["bad_count"] == 1


def test_ray_conversion_writes_the_clips_the_local_converter_writes(local_ray, tmp_path):
  pytest.importorskip("cv2")
  from data_pipeline.convert import ConvertConfig, convert
  from data_pipeline.distributed.ray_convert import convert_ray
  from tests.fixtures.convert import write_re10k

  src = str(tmp_path / "src")
  for name in ("a", "b", "c"):
    write_re10k(src, name)
  cam = os.path.join(src, "train", "b.txt")
  lines = open(cam).read().splitlines()
  open(cam, "w").write("\n".join(lines[:-1] + ["1 2 3"]) + "\n")
  cfg = ConvertConfig(size=32, frames_per_clip=3, skip_bad=True)
  local = convert("re10k", src, str(tmp_path / "local"), cfg)
  convert("re10k", src, str(tmp_path / "ray"), dataclasses.replace(cfg, max_sequences=1))  # a partial run: a only
  s = convert_ray("re10k", src, str(tmp_path / "ray"), cfg, workers=2)
  assert s.skipped_done == 1 and s.converted == 1 and list(s.bad) == ["train__b"] and f"{cam}:7" in s.bad["train__b"]
  a = clip_format.list_clips(str(tmp_path / "local"))
  b = clip_format.list_clips(str(tmp_path / "ray"))
  assert [os.path.basename(p) for p in a] == [os.path.basename(p) for p in b] and len(a) == local.clips == 4
  for pa, pb in zip(a, b):
    ca, cb = clip_format.load_clip(pa), clip_format.load_clip(pb)
    np.testing.assert_array_equal(ca.rgb, cb.rgb)
    np.testing.assert_array_equal(ca.poses, cb.poses)
