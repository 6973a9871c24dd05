"""Flow over several frames in the token store: computed from geometry, stored, sequenced."""

import numpy as np
import pytest

from data_pipeline.clip_format import save_clip
from data_pipeline.pair_flow import flow_between
from data_pipeline.preprocess import preprocess
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.synthetic.config import SyntheticConfig
from data_pipeline.synthetic.generate import generate_clip
from data_pipeline.token_store import StoreError, StoreWriter, TokenStore, make_plan
from data_pipeline.training_sequences import SequenceBuilder
from tests.fixtures.data import tiny_config

GAPS = 3


@pytest.fixture(scope="module")
def gap_store(tmp_path_factory):
  root = tmp_path_factory.mktemp("gaps")
  cfg = SyntheticConfig(size=64, frames=5, min_objects=2, max_objects=3, static_object_prob=0.0, supersample=1)
  clips = [generate_clip(seed, cfg) for seed in (1, 2)]
  for i, c in enumerate(clips):
    save_clip(c, str(root / "clips" / f"clip_{i}"))
  config = tiny_config(str(root / "store"))
  config.data.flow_gaps = GAPS
  codecs = reference_codecs(config.sequence)
  preprocess(str(root / "clips"), str(root / "store"), codecs, config.sequence, flow_gaps=GAPS)
  return clips, TokenStore(str(root / "store")), codecs, config


def test_pair_flow_is_gammas_flow_and_agrees_with_the_clips_own(gap_store):
  from geometry import geometrize

  clips, *_ = gap_store
  c = clips[0]
  for t in range(3):
    flow, valid = flow_between(c, t, t + 1)
    # where the clip's (visibility-tested) flow is valid, Gamma's rule is valid and equal ...
    assert np.all(valid[c.flow_valid[t]])
    np.testing.assert_allclose(flow[c.flow_valid[t]], c.flow[t][c.flow_valid[t]], atol=1e-3)
    # ... and it is exactly what the simulator prompts Psi with
    cond = geometrize(c.depth[t], c.K, c.poses[t], c.poses[t + 1], seg=c.seg[t], motions=c.motions(t, t + 1))
    np.testing.assert_array_equal(valid, cond.flow_valid)
    np.testing.assert_allclose(flow, cond.flow, atol=1e-4)


def test_store_holds_each_gap_as_its_codec_encodes_it(gap_store):
  clips, store, codecs, _ = gap_store
  assert store.flow_gaps.tolist() == [GAPS, GAPS]
  for g in (2, 3):
    got = store.read([(f"flow@{g}", 0, range(5 - g))])[0]
    flows = [flow_between(clips[0], t, t + g) for t in range(5 - g)]  # Gamma's flow over g frames
    want = codecs["flow"].encode(np.stack([np.where(v[..., None], f, 0.0) for f, v in flows]).astype(np.float32))
    np.testing.assert_array_equal(got, np.asarray(want))
  # longer gaps move further: the mean flow magnitude grows with the gap here (moving objects)
  mags = [np.abs(flow_between(clips[1], 0, g)[0]).mean() for g in (1, 2, 3)]
  assert mags[0] < mags[1] < mags[2]


def test_sequences_take_flow_at_the_gap_between_their_frames(gap_store):
  _, store, _, config = gap_store
  config.data.regimes = dict(far=dict(prob=1.0, gap=(2, 3)))
  builder = SequenceBuilder(store, SequenceRecipe.from_config(config), seed=0)
  seen = set()
  for i in range(60):
    plan = builder.plan(0, i, 0)
    if "flow" not in [m for m, _ in plan.segments]:
      continue
    gaps = np.diff(plan.frames)
    assert gaps.min() >= 1 and gaps.max() <= GAPS
    seen.update(gaps.tolist())
    builder.build(plan, 0)  # reads flow@g for every gap it drew
  assert {2, 3} <= seen


def test_a_hole_in_the_gaps_is_refused(tmp_path):
  plan = make_plan(
    image_size=64,
    patch_size=16,
    max_frames=4,
    clip_names=["a"],
    modalities={
      "rgb": dict(n_codes=1, codebook_size=8, codec="x"),
      "flow": dict(n_codes=1, codebook_size=8, codec="y"),
    },
    flow_gaps=3,
  )
  w = StoreWriter(str(tmp_path / "s"), plan)
  z = lambda t: np.zeros((t, 4, 4, 1), np.int32)
  with pytest.raises(StoreError, match="without holes"):
    w.write_clip("a", {"rgb": z(4), "flow": z(3), "flow@3": z(1)})
  with pytest.raises(ValueError, match="flow_gaps"):
    make_plan(image_size=64, patch_size=16, max_frames=4, clip_names=["a"], modalities={}, flow_gaps=4)
