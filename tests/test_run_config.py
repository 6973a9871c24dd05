"""WORKDIR/config.json round trip and the model-mismatch check (no training)."""

import pytest
from ml_collections import ConfigDict

from p3sim_jax.train import run_config


def _config(d_model=64, sections=(4, 4, 4, 4)):
  return ConfigDict(dict(model=dict(d_model=d_model, rope_sections=sections), seed=0))


def test_same_model_passes_and_tuples_compare_equal_to_saved_lists(tmp_path):
  run_config.save(str(tmp_path), _config())
  assert run_config.model_differences(str(tmp_path), _config().model) == {}
  run_config.check_same_model(str(tmp_path), _config().model, "--config")


def test_another_model_is_named_field_by_field(tmp_path):
  run_config.save(str(tmp_path), _config())
  diffs = run_config.model_differences(str(tmp_path), _config(d_model=128, sections=(8, 0, 4, 4)).model)
  assert diffs == {"d_model": (64, 128), "rope_sections": ([4, 4, 4, 4], [8, 0, 4, 4])}
  with pytest.raises(ValueError, match=r"d_model: run 64 vs --config 128"):
    run_config.check_same_model(str(tmp_path), _config(d_model=128).model, "--config")


def test_no_saved_config_means_nothing_to_compare_and_corrupt_file_is_an_error(tmp_path):
  assert run_config.model_differences(str(tmp_path), _config().model) == {}
  (tmp_path / "config.json").write_text("{not json")
  with pytest.raises(ValueError, match="not a pretraining config"):
    run_config.saved_model_block(str(tmp_path))
