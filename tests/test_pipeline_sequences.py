"""Training sequences: exact length, the allocator, the layout rules, loss weights, determinism."""

import numpy as np
import pytest

from data_pipeline.allocator import InfeasibleError, allocate, is_feasible
from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.token_store import TokenStore
from data_pipeline.training_sequences import SequenceBuilder, example_rng
from experiments.configs import common_sequence as cs
from p3sim_jax.sequence import parse
from tests.fixtures.data import build_tiny_store, tiny_config

ALL = {"rgb": True, "depth": True, "flow": True}


def test_allocator_hits_length_exactly_within_caps():
  rng = np.random.default_rng(0)
  for _ in range(300):
    n = int(rng.integers(2, 9))
    costs = rng.choice([3, 5], n)
    hi = rng.integers(1, 65, n)
    lo = (hi * rng.random(n) * 0.5).astype(int)
    top = int((costs * hi).sum())
    length = int(rng.integers(int((costs * lo).sum()), top + 1))
    if not is_feasible(costs, lo, hi, length):
      with pytest.raises(InfeasibleError):
        allocate(rng, costs, lo, hi, length)
      continue
    k = allocate(rng, costs, lo, hi, length)
    assert int((costs * k).sum()) == length
    assert (k >= lo).all() and (k <= hi).all()


def test_rgb_only_cannot_fill_4096():
  # 5 tokens per rgb patch and 4096 % 5 == 1: why every mode carries some depth/flow.
  assert not is_feasible([5] * 4, [0] * 4, [256] * 4, 4096)
  assert is_feasible([5] * 4 + [3], [0] * 5, [256] * 4 + [64], 4096)


@pytest.mark.parametrize("size,length", [(256, 4096), (256, 8192), (128, 1024), (64, 256)])
def test_presets_exact_length(size, length):
  c = cs.get_config()
  c.sequence = cs.sequence_config(image_size=size, length=length)
  r = SequenceRecipe.from_config(c)
  v = r.vocab
  rng = np.random.default_rng(size + length)
  seen = set()
  for _ in range(60):
    p = r.plan(rng, 8, ALL)
    seen.add(p.mode)
    assert sum(int(k) * v.tokens_per_patch(m) for (m, _), k in zip(p.segments, p.counts)) == length
    for _segment, k, idx in zip(p.segments, p.counts, p.patches):
      assert idx.shape == (k,) and len(set(idx.tolist())) == k  # no patch twice
  if length == 8192:  # at 256 px only 4-frame rgb+depth(+flow) can fill 8192 exactly
    assert set(r.mode_probs) == {"rgb_depth", "rgb_depth_flow"}
  else:
    assert len(seen) >= 3


def test_layout_rules():
  c = cs.get_config()
  r = SequenceRecipe.from_config(c)
  rng = np.random.default_rng(5)
  depth_before = depth_after = 0
  for _ in range(100):
    p = r.plan(rng, 8, ALL)
    f = len(p.frames)
    assert 2 <= f <= 4 and (np.diff(p.frames) >= 1).all() and p.frames[-1] < 8
    rgb_pos = {t: i for i, (m, t) in enumerate(p.segments) if m == "rgb"}
    assert sorted(rgb_pos) == list(range(f)) and list(rgb_pos.values()) == sorted(rgb_pos.values())
    for i, (m, t) in enumerate(p.segments):
      if m == "flow":  # between the RGB frames it connects
        assert t >= 1 and rgb_pos[t - 1] < i < rgb_pos[t]
        assert p.frames[t] - p.frames[t - 1] == 1
      if m == "depth":  # right before or right after its RGB (flow may precede)
        assert abs(i - rgb_pos[t]) == 1
        depth_before += i < rgb_pos[t]
        depth_after += i > rgb_pos[t]
    assert p.counts[p.segments.index(("rgb", 0))] == r.vocab.num_patches  # rgb_first keep (1, 1)
  assert depth_before > 10 and depth_after > 10


def test_modes_without_rgb():
  c = cs.get_config()
  for name in c.data.modes:
    c.data.modes[name].prob = 0.0
  c.data.modes.rgb_depth_flow.update(prob=1.0, modalities="depth,flow", frames=(4,))
  c.sequence = cs.sequence_config(image_size=64, length=120)
  r = SequenceRecipe.from_config(c)
  rng = np.random.default_rng(1)
  for _ in range(20):
    p = r.plan(rng, 8, ALL)
    assert {m for m, _ in p.segments} == {"depth", "flow"}
    assert sum(int(k) * 3 for k in p.counts) == 120
    depth_pos = {t: i for i, (m, t) in enumerate(p.segments) if m == "depth"}
    for i, (m, t) in enumerate(p.segments):
      if m == "flow":  # between the frames it connects
        assert depth_pos[t - 1] < i < depth_pos[t]


def test_regimes_and_missing_modalities():
  c = cs.get_config()
  c.data.modes.rgb_depth_flow.prob = 0.0
  c.data.modes.rgb_flow.prob = 0.0
  c.data.regimes = dict(far=dict(prob=1.0, gap=(3, 3)))
  r = SequenceRecipe.from_config(c)
  rng = np.random.default_rng(0)
  for _ in range(30):
    p = r.plan(rng, 16, {"rgb": True, "depth": True})
    assert p.regime == "far" and (np.diff(p.frames) == 3).all()
    p = r.plan(rng, 5, {"rgb": True, "depth": True})  # too short for gap 3: gaps shrink
    assert p.frames[-1] < 5 and (np.diff(p.frames) >= 1).all()
  with pytest.raises(ValueError, match="no mode fits"):
    r.plan(rng, 8, {"rgb": True})  # every mode needs depth here


@pytest.fixture(scope="module")
def builder(tmp_path_factory):
  d = tmp_path_factory.mktemp("seq")
  build_tiny_store(str(d / "clips"), str(d / "store"))
  c = tiny_config(str(d / "store"))
  return SequenceBuilder(TokenStore(str(d / "store")), SequenceRecipe.from_config(c), seed=3)


def test_builder_examples(builder):
  v = builder.vocab
  modes = set()
  for i in range(40):
    clip = i % len(builder.usable_clips)
    plan = builder.plan(0, i, clip)
    modes.add(plan.mode)
    ex = builder.build(plan, clip)
    assert ex["tokens"].shape == (256,) and ex["positions"].shape == (256, 4)
    assert ex["tokens"].dtype == np.int32 and ex["loss_weights"].dtype == np.float32
    is_ptr = ex["modality"] % 2 == 1
    w = ex["loss_weights"]
    assert (w[is_ptr] == 0).all() and (w[ex["positions"][:, 2] == 0] == 0).all()
    assert (w[~is_ptr & (ex["positions"][:, 2] > 0)] == 1).all()
    # The values are the store's codes of the planned frames.
    parsed = parse(v, ex["tokens"])
    for (m, t), k in zip(plan.segments, plan.counts):
      if not k:
        continue
      f = plan.frames[t - 1] if m == "flow" else plan.frames[t]
      grid = builder.store.read([(m, clip, [int(f)])])[0][0]
      pres = parsed.present[(m, t)]
      assert pres.sum() == k
      np.testing.assert_array_equal(parsed.codes[(m, t)][pres], grid[pres])
  assert len(modes) >= 3


def test_deterministic_in_seed_epoch_index(builder):
  a = builder(17, 2)
  b = builder(17, 2)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k])
  other_seed = SequenceBuilder(builder.store, builder.recipe, seed=4)
  assert not np.array_equal(other_seed(17, 2)["tokens"], a["tokens"])
  n = len(builder.usable_clips)
  assert not np.array_equal(builder(17 + n, 2)["tokens"], a["tokens"])  # next epoch, same clip
  # Keys are distinct per (seed, epoch, index).
  assert example_rng(0, 1, 0).random() != example_rng(0, 0, 1).random()


def test_clips_missing_modalities(tmp_path):
  from data_pipeline.clip_format import save_clip
  from data_pipeline.preprocess import preprocess
  from data_pipeline.random_clips import random_clip, write_random_clips
  from data_pipeline.reference_codec import reference_codecs

  write_random_clips(str(tmp_path / "clips"), 2)
  save_clip(random_clip(7, flow=False), str(tmp_path / "clips" / "clip_rgbd"))
  save_clip(random_clip(8, depth=False, flow=False), str(tmp_path / "clips" / "clip_rgb"))
  c = tiny_config(str(tmp_path / "store"))
  preprocess(str(tmp_path / "clips"), str(tmp_path / "store"), reference_codecs(c.sequence), c.sequence)
  store = TokenStore(str(tmp_path / "store"))
  b = SequenceBuilder(store, SequenceRecipe.from_config(c), seed=0)
  names = [store.names[i] for i in b.usable_clips]
  assert names == ["clip_000", "clip_001", "clip_rgbd"]  # rgb alone fills no mode exactly
  rgbd = int(b.usable_clips[2])
  for i in range(20):
    plan = b.plan(0, i, rgbd)
    assert "flow" not in {m for m, _ in plan.segments}
    assert b.build(plan, rgbd)["tokens"].shape == (256,)
