"""atomic_directory: readers see the old directory or the whole new one, never a part."""

import os

import pytest

from p3sim_jax.atomic_dir import atomic_directory


def _write(path, text):
  with open(path, "w") as f:
    f.write(text)


def test_replaces_an_existing_directory_and_leaves_no_siblings(tmp_path):
  target = tmp_path / "out"
  with atomic_directory(str(target)) as tmp:
    _write(os.path.join(tmp, "a.txt"), "old")
  with atomic_directory(str(target)) as tmp:
    assert not os.path.exists(os.path.join(tmp, "a.txt"))  # starts empty
    _write(os.path.join(tmp, "b.txt"), "new")
  assert sorted(os.listdir(target)) == ["b.txt"]
  assert os.listdir(tmp_path) == ["out"]  # no tmp/old leftovers


def test_a_failure_keeps_the_old_directory_and_removes_the_partial_one(tmp_path):
  target = tmp_path / "out"
  with atomic_directory(str(target)) as tmp:
    _write(os.path.join(tmp, "a.txt"), "old")
  with pytest.raises(RuntimeError, match="disk full"):
    with atomic_directory(str(target)) as tmp:
      _write(os.path.join(tmp, "half.txt"), "partial")
      raise RuntimeError("disk full")
  assert sorted(os.listdir(target)) == ["a.txt"]
  assert open(target / "a.txt").read() == "old"
  assert os.listdir(tmp_path) == ["out"]
