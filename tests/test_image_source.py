"""Image datasets for the tokenizers: layouts, ArrayRecord packing, sharding, bad files, resume."""

import io
import json
import logging
import os

import numpy as np
import pytest
from PIL import Image

from data_pipeline.images import ImageSource, decode_crop, list_images, pack_images, shard_paths


def _photo(seed: int, h: int, w: int) -> Image.Image:
  rng = np.random.default_rng(seed)
  yy, xx = np.mgrid[:h, :w] / max(h, w)
  base = np.stack([np.sin(7 * xx + seed), np.cos(5 * yy - seed), xx * yy], -1) * 0.4 + 0.5
  return Image.fromarray(np.clip((base + rng.normal(0, 0.05, base.shape)) * 255, 0, 255).astype(np.uint8))


@pytest.fixture(scope="module")
def imagenet(tmp_path_factory):
  """ImageNet's layout, train/<wnid>/*.JPEG: 3 classes x 6 images of varied sizes."""
  root = tmp_path_factory.mktemp("imagenet") / "train"
  for c, wnid in enumerate(("n01440764", "n01443537", "n01484850")):
    os.makedirs(root / wnid)
    for i in range(6):
      _photo(10 * c + i, 48 + 4 * i, 64 - 2 * i).save(root / wnid / f"{wnid}_{i}.JPEG", quality=90)
  return str(root)


def _bad_files(root):
  with open(os.path.join(root, "corrupt.jpg"), "wb") as f:
    f.write(b"\xff\xd8\xff\xe0 not really a jpeg")
  buf = io.BytesIO()
  _photo(99, 64, 64).save(buf, format="JPEG")
  with open(os.path.join(root, "truncated.jpg"), "wb") as f:
    f.write(buf.getvalue()[: len(buf.getvalue()) // 2])


def test_layouts_list_the_same_images(imagenet, tmp_path):
  nested = list_images(imagenet)
  assert len(nested) == 18 and nested == sorted(nested)
  assert all(os.path.basename(os.path.dirname(p)).startswith("n01") for p in nested)
  flat = tmp_path / "flat"
  os.makedirs(flat)
  for p in nested:
    os.symlink(p, flat / os.path.basename(p))
  (flat / "notes.md").write_text("not an image")
  assert [os.path.basename(p) for p in list_images(str(flat))] == sorted(os.path.basename(p) for p in nested)
  rel = [os.path.relpath(p, tmp_path) for p in nested]
  (tmp_path / "list.txt").write_text("# a file list\n" + "\n".join(reversed(rel)) + "\n\n")
  assert list_images(str(tmp_path / "list.txt")) == nested[::-1]  # in its own order
  (tmp_path / "list.csv").write_text("ImageID,Subset\n" + "".join(f"{r},train\n" for r in rel))
  assert list_images(str(tmp_path / "list.csv")) == nested
  os.makedirs(tmp_path / "empty")
  with pytest.raises(ValueError, match="no image files"):
    list_images(str(tmp_path / "empty"))
  with pytest.raises(ValueError, match="neither a directory nor a file list"):
    list_images(str(tmp_path / "missing"))


def test_arrayrecord_shards_read_like_the_files(imagenet, tmp_path):
  paths = list_images(imagenet)
  index = pack_images(paths, str(tmp_path / "ar"), shards=3, short_side=0)  # the files' own bytes
  assert index["records"] == 18 and len(shard_paths(str(tmp_path / "ar"))) == 3
  files, records = ImageSource(imagenet, heldout=2), ImageSource(str(tmp_path / "ar"), heldout=2)
  assert (files.kind, records.kind, len(records)) == ("files", "arrayrecord", 18)
  name, _ = records.reader[0]
  assert name == os.path.relpath(paths[0], imagenet)  # keeps the class folder
  kw = dict(size=24, seed=3, process_index=0, process_count=1)
  a, b = files.train_stream(**kw).sample(20), records.train_stream(**kw).sample(20)
  np.testing.assert_array_equal(a["x"], b["x"])  # same bytes, same order, same crops
  np.testing.assert_array_equal(files.heldout(24)[0], records.heldout(24)[0])
  with pytest.raises(FileExistsError):
    pack_images(paths, str(tmp_path / "ar"))
  small = pack_images(paths[:4], str(tmp_path / "small"), short_side=32)  # resized, re-encoded
  assert small["records"] == 4
  img = Image.open(io.BytesIO(ImageSource(str(tmp_path / "small")).reader[0][1]))
  assert min(img.size) == 32


def test_crops_have_the_training_size_and_vary(imagenet):
  stream = ImageSource(imagenet, heldout=2).train_stream(32, seed=0, process_index=0, process_count=1)
  b = stream.sample(16)
  assert b["x"].shape == (16, 32, 32, 3) and b["x"].dtype == np.float32 and b["mask"].shape == (16, 32, 32, 1)
  assert 0.0 <= b["x"].min() and b["x"].max() <= 1.0
  assert len({x.tobytes() for x in b["x"]}) == 16
  data = open(list_images(imagenet)[0], "rb").read()
  centre = decode_crop(data, 16, None)
  assert centre.shape == (16, 16, 3) and np.array_equal(centre, decode_crop(data, 16, None))


def test_hosts_read_disjoint_shares(imagenet):
  source = ImageSource(imagenet, heldout=2)
  seen = []
  for host in range(3):
    stream = source.train_stream(16, seed=0, process_index=host, process_count=3)
    idx = source.train_index[host::3]
    assert len(idx) > 0
    seen.append(set(idx.tolist()))
    stream.sample(2)
  assert set.union(*seen) == set(source.train_index.tolist()) and sum(map(len, seen)) == len(source.train_index)
  assert not set(source.heldout_index.tolist()) & set.union(*seen)
  with pytest.raises(ValueError, match="process_index 3"):
    source.train_stream(16, seed=0, process_index=3, process_count=3)


def test_bad_files_are_named_skipped_and_counted(imagenet, tmp_path, caplog):
  root = tmp_path / "photos"
  os.makedirs(root)
  for i, p in enumerate(list_images(imagenet)[:6]):
    os.symlink(p, root / f"ok_{i}.jpg")
  _bad_files(str(root))
  source = ImageSource(str(root), heldout=0)
  stream = source.train_stream(16, seed=0, threads=1, process_index=0, process_count=1)
  with caplog.at_level(logging.WARNING):
    b = stream.sample(20)  # more than an epoch: the bad ones come up and are skipped
  assert b["x"].shape == (20, 16, 16, 3)
  assert sorted(os.path.basename(f) for f in stream.bad_files) == ["corrupt.jpg", "truncated.jpg"]
  text = caplog.text
  assert "corrupt.jpg" in text and "truncated.jpg" in text
  assert text.count("truncated.jpg") == 1  # named once, not once per epoch
  index = pack_images(list_images(str(root)), str(tmp_path / "ar"), short_side=0)
  assert index["records"] == 6 and sorted(os.path.basename(s["path"]) for s in index["skipped"]) == [
    "corrupt.jpg",
    "truncated.jpg",
  ]


def test_resume_from_the_state_is_bit_exact_across_epochs(imagenet, tmp_path):
  ar = str(tmp_path / "ar")
  pack_images(list_images(imagenet), ar, shards=2, short_side=40)
  for spec in (imagenet, ar):
    source = ImageSource(spec, heldout=2)
    kw = dict(size=16, seed=7, threads=2, process_index=0, process_count=1)
    first = source.train_stream(**kw)
    first.sample(11)
    state = json.loads(json.dumps(first.get_state()))  # JSON-able (it goes into the checkpoint)
    want = first.sample(30)  # crosses the 16-image epoch boundary
    second = source.train_stream(**kw)
    second.set_state(state)
    np.testing.assert_array_equal(second.sample(30)["x"], want["x"])
    other = ImageSource(spec, heldout=2).train_stream(**{**kw, "seed": 8})
    other.set_state(state)
    assert not np.array_equal(other.sample(30)["x"], want["x"])  # the order is the seed's


def test_mixture_draws_by_weight_and_resumes():
  from p3sim_jax.tokenizer.train import FrameSampler, MixedSource, parse_mix

  assert parse_mix("images=0.8, clips=0.2") == {"images": 0.8, "clips": 0.2}
  with pytest.raises(ValueError, match="not a number"):
    parse_mix("images=a")
  ones, zeros = np.ones((4, 8, 8, 3), np.float32), np.zeros((4, 8, 8, 3), np.float32)
  m1 = np.ones((4, 8, 8, 1), np.float32)

  def make():
    return MixedSource(
      {"a": FrameSampler("rgb", ones, m1, 0), "b": FrameSampler("rgb", zeros, m1, 1)}, {"a": 3.0, "b": 1.0}, seed=0
    )

  mix = make()
  rows = np.concatenate([mix.sample(16)["x"][:, 0, 0, 0] for _ in range(50)])
  assert 0.7 < rows.mean() < 0.8
  state = json.loads(json.dumps(mix.get_state()))
  want = mix.sample(16)["x"]
  again = make()
  again.set_state(state)
  np.testing.assert_array_equal(again.sample(16)["x"], want)
