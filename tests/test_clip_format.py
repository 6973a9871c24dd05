"""The clip format: round trip, atomic writes, and load errors that name the clip and field."""

import json
import os

import numpy as np
import pytest

from data_pipeline.clip_format import ClipFormatError, check_se3, list_clips, load_clip, save_clip
from data_pipeline.synthetic import SyntheticConfig, generate_clip


@pytest.fixture(scope="module")
def clip():
  return generate_clip(7, SyntheticConfig(size=32, frames=3))


@pytest.fixture()
def saved(clip, tmp_path):
  path = tmp_path / "clip_a"
  save_clip(clip, str(path))
  return path


def test_round_trip(clip, saved):
  back = load_clip(str(saved))
  np.testing.assert_allclose(back.rgb, clip.rgb, atol=0.5 / 255 + 1e-7)  # stored as uint8
  for field in ("depth", "seg", "flow", "flow_valid", "K", "poses", "object_poses", "object_labels"):
    np.testing.assert_array_equal(getattr(back, field), getattr(clip, field), err_msg=field)
  assert back.meta["source"] == "synthetic" and back.meta["frames"] == 3
  for label, M in clip.motions(0, 2).items():
    np.testing.assert_allclose(back.motions(0, 2)[label], M)


def test_motions_move_object_poses(clip):
  motions = clip.motions(0, 1)
  for i, label in enumerate(clip.object_labels):
    np.testing.assert_allclose(motions[int(label)] @ clip.object_poses[0, i], clip.object_poses[1, i], atol=1e-12)
  np.testing.assert_array_equal(motions[0], np.eye(4))


def test_list_clips_ignores_in_progress_dirs(saved, tmp_path):
  os.makedirs(tmp_path / ".clip_b.tmp-123")  # what a killed writer leaves behind
  (tmp_path / ".clip_b.tmp-123" / "rgb.npy").write_bytes(b"partial")
  assert list_clips(str(tmp_path)) == [str(saved)]


def test_real_clip_without_optional_fields(tmp_path, clip):
  from data_pipeline.clip_format import Clip

  real = Clip(rgb=clip.rgb, K=clip.K, poses=clip.poses, depth=clip.depth, meta={"source": "real"})
  save_clip(real, str(tmp_path / "real"))
  back = load_clip(str(tmp_path / "real"))
  assert back.flow is None and back.seg is None and back.motions(0, 1) is None
  np.testing.assert_array_equal(back.depth, clip.depth)


def _corrupt(path, field, array):
  np.save(os.path.join(path, f"{field}.npy"), array)


@pytest.mark.parametrize(
  "field,array,message",
  [
    ("depth", np.zeros((3, 31, 32), np.float32), "field 'depth'"),
    ("depth", np.zeros((3, 32, 32), np.float64), "expected dtype float32"),
    ("seg", np.zeros((2, 32, 32), np.int32), "field 'seg'"),
    ("flow", np.zeros((3, 32, 32, 2), np.float32), "field 'flow'"),
    ("poses", np.tile(np.diag([1.0, 1, -1, 1]), (3, 1, 1)), "determinant"),
    ("poses", np.tile(np.diag([2.0, 1, 1, 1]), (3, 1, 1)), "orthonormal"),
    ("poses", np.full((3, 4, 4), np.nan), "non-finite"),
    ("K", np.zeros((3, 3)), "field 'K'"),
  ],
)
def test_load_errors_name_clip_and_field(saved, field, array, message):
  _corrupt(str(saved), field, array)
  with pytest.raises(ClipFormatError, match=message) as e:
    load_clip(str(saved))
  assert "clip_a" in str(e.value)


def test_missing_and_garbage_files(saved):
  (saved / "rgb.npy").write_bytes(b"not an npy file")
  with pytest.raises(ClipFormatError, match="clip 'clip_a', field 'rgb': cannot read"):
    load_clip(str(saved))
  os.remove(saved / "rgb.npy")
  with pytest.raises(ClipFormatError, match="required field 'rgb' is missing"):
    load_clip(str(saved))
  os.remove(saved / "meta.json")
  with pytest.raises(ClipFormatError, match="missing meta.json"):
    load_clip(str(saved))


def test_wrong_format_version(saved):
  meta = json.loads((saved / "meta.json").read_text())
  (saved / "meta.json").write_text(json.dumps(dict(meta, version=99)))
  with pytest.raises(ClipFormatError, match="version=99"):
    load_clip(str(saved))


def test_save_rejects_bad_clip_and_writes_nothing(clip, tmp_path):
  import dataclasses

  bad = dataclasses.replace(clip, depth=clip.depth[:, :-1])
  with pytest.raises(ClipFormatError, match="field 'depth'"):
    save_clip(bad, str(tmp_path / "bad"))
  assert os.listdir(tmp_path) == []


def test_check_se3_accepts_rigid():
  from scipy.spatial.transform import Rotation

  m = np.eye(4)
  m[:3, :3] = Rotation.from_euler("xyz", [0.3, -1.2, 2.0]).as_matrix()
  m[:3, 3] = [1, 2, 3]
  check_se3(m, "m")
  m[3, 0] = 0.5
  with pytest.raises(ClipFormatError, match="last row"):
    check_se3(m, "m")
