"""Bad input to the converters: each gets an error naming the file (and line); nothing half-written."""

import gzip
import json
import os
import shutil

import numpy as np
import pytest
from PIL import Image

from data_pipeline.clip_format import list_clips, load_clip
from data_pipeline.convert import ConvertConfig, ConvertError, convert
from tests.fixtures.convert import (
  camera_poses,
  write_co3d,
  write_image_folder,
  write_nerfstudio,
  write_poses_file,
  write_re10k,
)

pytest.importorskip("cv2")
CFG = ConvertConfig(size=32, frames_per_clip=3)


def _lines(path):
  with open(path) as f:
    return f.read().splitlines()


def _write_lines(path, lines):
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")


def test_re10k_nan_pose_names_file_and_line(tmp_path):
  cam = write_re10k(str(tmp_path / "src"))
  lines = _lines(cam)
  vals = lines[3].split()
  vals[10] = "nan"
  lines[3] = " ".join(vals)
  _write_lines(cam, lines)
  with pytest.raises(ConvertError, match=rf"{cam}:4: non-finite"):
    convert("re10k", str(tmp_path / "src"), str(tmp_path / "out"), CFG)


def test_re10k_short_row_and_non_rigid_pose(tmp_path):
  cam = write_re10k(str(tmp_path / "src"))
  lines = _lines(cam)
  _write_lines(cam, lines[:2] + [" ".join(lines[2].split()[:-1])] + lines[3:])
  with pytest.raises(ConvertError, match=rf"{cam}:3: expected 19 numbers, got 18"):
    convert("re10k", str(tmp_path / "src"), str(tmp_path / "out"), CFG)
  vals = lines[2].split()
  vals[7] = "2.0"  # rotation entry: no longer orthonormal
  _write_lines(cam, lines[:2] + [" ".join(vals)] + lines[3:])
  with pytest.raises(ConvertError, match=rf"{cam}:3: camera-from-world"):
    convert("re10k", str(tmp_path / "src"), str(tmp_path / "out"), CFG)


def test_re10k_row_without_its_image_names_the_line(tmp_path):
  cam = write_re10k(str(tmp_path / "src"))
  frames = str(tmp_path / "src" / "frames" / "seq_a")
  os.remove(os.path.join(frames, sorted(os.listdir(frames))[4]))  # in the second clip
  out = str(tmp_path / "out")
  with pytest.raises(ConvertError, match=rf"{cam}:6: no frame 1133464\.\* .*\(1 of 6 camera rows have no image\)"):
    convert("re10k", str(tmp_path / "src"), out, CFG)
  assert list_clips(out) == []  # found before the first clip is written


def test_re10k_more_images_than_rows_uses_the_rows_timestamps(tmp_path):
  # All of a video's frames extracted, the camera file naming some: the rows pick theirs.
  write_re10k(str(tmp_path / "src"))
  frames = str(tmp_path / "src" / "frames" / "seq_a")
  first = os.path.join(frames, sorted(os.listdir(frames))[0])
  for ts in (999000, 1016683, 1500000):  # before, between and after the rows' timestamps
    shutil.copy(first, os.path.join(frames, f"{ts}.png"))
  s = convert("re10k", str(tmp_path / "src"), str(tmp_path / "out"), CFG)
  assert s.converted == 1 and s.clips == 2
  clips = [load_clip(p) for p in list_clips(str(tmp_path / "out"))]
  stamps = [ts for c in clips for ts in c.meta["timestamp_us"]]
  assert stamps == [1000000 + 33366 * i for i in range(6)]


def test_re10k_png_and_jpg_of_one_timestamp_is_an_error(tmp_path):
  write_re10k(str(tmp_path / "src"))
  frames = str(tmp_path / "src" / "frames" / "seq_a")
  Image.open(os.path.join(frames, "1033366.png")).save(os.path.join(frames, "1033366.jpg"))
  with pytest.raises(ConvertError, match=r"two images of timestamp 1033366: 1033366\.jpg and 1033366\.png"):
    convert("re10k", str(tmp_path / "src"), str(tmp_path / "out"), CFG)


def test_sequence_too_short_for_a_clip_is_named_and_not_marked_done(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  write_re10k(src, "long")
  write_re10k(src, "short", n=2)
  for _ in range(2):  # a rerun tries it again: it was never marked done
    s = convert("re10k", src, out, CFG)
    assert s.converted + s.skipped_done == 1 and s.bad == {}
    assert list(s.short) == ["train__short"] and "2 frames" in s.short["train__short"]
  assert s.skipped_done == 1 and not os.path.exists(os.path.join(out, ".converted", "train__short.json"))
  with open(os.path.join(out, "convert_summary.json")) as f:
    assert json.load(f)["short_count"] == 1


def test_rerun_with_other_clip_settings_is_an_error_naming_the_setting(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  write_re10k(src)
  convert("re10k", src, out, CFG)
  with pytest.raises(
    ConvertError, match=r"'train__seq_a' was converted with frames_per_clip=3, this run has frames_per_clip=2"
  ):
    convert("re10k", src, out, ConvertConfig(size=32, frames_per_clip=2))
  with pytest.raises(ConvertError, match="size=32, this run has size=48"):
    convert("re10k", src, out, ConvertConfig(size=48, frames_per_clip=3, skip_bad=True))  # not a bad sequence
  assert convert("re10k", src, out, ConvertConfig(size=32, frames_per_clip=3, max_sequences=5)).skipped_done == 1
  marker = os.path.join(out, ".converted", "train__seq_a.json")
  with open(marker) as f:
    made = json.load(f)
  assert made["settings"] == {"format": "re10k", "size": 32, "frames_per_clip": 3, "frame_stride": 1}
  del made["settings"]  # a marker that does not say how its clips were made is not trusted
  with open(marker, "w") as f:
    json.dump(made, f)
  with pytest.raises(ConvertError, match="does not record the settings"):
    convert("re10k", src, out, CFG)


def test_truncated_frame_names_the_file_and_writes_nothing(tmp_path):
  write_re10k(str(tmp_path / "src"))
  frames = str(tmp_path / "src" / "frames" / "seq_a")
  bad = os.path.join(frames, sorted(os.listdir(frames))[4])  # in the second clip
  data = open(bad, "rb").read()
  open(bad, "wb").write(data[: len(data) // 2])
  out = str(tmp_path / "out")
  with pytest.raises(ConvertError, match=f"cannot read image {bad}"):
    convert("re10k", str(tmp_path / "src"), out, CFG)
  assert list_clips(out) == []  # the first clip, already written, was removed again


def test_skip_bad_names_and_counts_the_sequence(tmp_path):
  src = str(tmp_path / "src")
  write_re10k(src, "good")
  cam = write_re10k(src, "broken")
  lines = _lines(cam)
  _write_lines(cam, lines[:-1] + ["1 2 3"])
  out = str(tmp_path / "out")
  s = convert("re10k", src, out, ConvertConfig(size=32, frames_per_clip=3, skip_bad=True))
  assert s.converted == 1 and list(s.bad) == ["train__broken"] and f"{cam}:7" in s.bad["train__broken"]
  assert [os.path.basename(p) for p in list_clips(out)] == ["train__good_0000", "train__good_0001"]
  with open(os.path.join(out, "convert_summary.json")) as f:
    assert json.load(f)["bad_count"] == 1


def test_co3d_depth_of_the_wrong_size(tmp_path):
  cat = write_co3d(str(tmp_path / "src"))
  d = os.path.join(cat, "101_1_1", "depths", "frame000002.jpg.geometric.png")
  Image.fromarray(np.zeros((10, 12), np.uint16)).save(d)
  with pytest.raises(ConvertError, match=f"{d}: depth map is 12x10, the image is 72x48"):
    convert("co3d", str(tmp_path / "src"), str(tmp_path / "out"), CFG)


def test_co3d_nan_viewpoint_and_corrupt_annotations(tmp_path):
  cat = write_co3d(str(tmp_path / "src"))
  ann = os.path.join(cat, "frame_annotations.jgz")
  with gzip.open(ann, "rt") as f:
    recs = json.load(f)
  recs[0]["viewpoint"]["T"][1] = float("nan")
  with gzip.open(ann, "wt") as f:
    json.dump(recs, f)
  with pytest.raises(ConvertError, match=f"{ann}: record 0 .* non-finite"):
    convert("co3d", str(tmp_path / "src"), str(tmp_path / "out"), CFG)
  open(ann, "wb").write(b"\x1f\x8b garbage")
  with pytest.raises(ConvertError, match=f"{ann}: cannot read frame annotations"):
    convert("co3d", str(tmp_path / "src"), str(tmp_path / "out"), CFG)


def test_nerfstudio_missing_image_and_bad_matrix(tmp_path):
  scene = write_nerfstudio(str(tmp_path / "src"))
  os.remove(os.path.join(scene, "images", "frame_00001.png"))
  with pytest.raises(ConvertError, match="image not found: .*frame_00001.png"):
    convert("nerfstudio", scene, str(tmp_path / "out"), CFG)
  scene = write_nerfstudio(str(tmp_path / "src2"))
  tf = os.path.join(scene, "transforms.json")
  meta = json.load(open(tf))
  meta["frames"][0]["transform_matrix"][0][0] = 3.0
  json.dump(meta, open(tf, "w"))
  with pytest.raises(ConvertError, match="transforms.json: frame 'images/frame_00005.png'"):
    convert("nerfstudio", scene, str(tmp_path / "out2"), CFG)


def test_video_pose_rows_differ_from_frames(tmp_path):
  folder = write_image_folder(str(tmp_path / "src" / "cap"))
  write_poses_file(os.path.join(folder, "poses.txt"), camera_poses(5))
  with pytest.raises(ConvertError, match="5 pose rows but 6 images"):
    convert("video", folder, str(tmp_path / "out"), CFG)
  poses = camera_poses(6)
  poses[2, 0, 3] = np.nan
  write_poses_file(os.path.join(folder, "poses.txt"), poses)
  with pytest.raises(ConvertError, match=r"poses.txt:4: non-finite"):
    convert("video", folder, str(tmp_path / "out"), CFG)


def test_video_that_will_not_decode(tmp_path):
  bad = tmp_path / "src" / "broken.mp4"
  bad.parent.mkdir()
  bad.write_bytes(os.urandom(2048))
  with pytest.raises(ConvertError, match="broken.mp4: video (will not open|decodes no frame)"):
    convert("video", str(bad), str(tmp_path / "out"), CFG)


def test_video_without_poses_needs_a_pose_estimator(tmp_path):
  folder = write_image_folder(str(tmp_path / "src" / "cap"), poses=False)
  with pytest.raises(ConvertError, match="no poses in the source and no pose estimator"):
    convert("video", folder, str(tmp_path / "out"), CFG)
