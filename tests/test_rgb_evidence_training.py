"""Training sequences with target-RGB evidence rendered by Gamma (issue #23, item 3).

A token store built with data.rgb_evidence holds, per gap g, frame t's RGB rendered into
frame t + g by Gamma through the RGB codec, plus a validity channel (rgb_render@g). The
sim_step-style mode then gives Psi those rendered codes on the valid patches of the target
slot (unsupervised evidence, after the flow and before the target depth, where the
simulator's prompt puts rgb_sparse), and supervises the true codes on the other patches.
"""

import numpy as np
import pytest
from ml_collections import ConfigDict

from data_pipeline.clip_format import load_clip, save_clip
from data_pipeline.preprocess import fit_clip, preprocess
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.token_store import TokenStore
from data_pipeline.training_sequences import SequenceBuilder, with_rgb_evidence
from geometry import EvidenceRule, geometrize, rgb_evidence
from p3sim_jax.sequence import Vocabulary
from tests.fixtures.data import tiny_config

SIZE, FRAMES, GAPS = 64, 4, 2
FULL = (1.0, 1.0)


def _config(store: str, rgb_evidence: bool) -> ConfigDict:
  # One simulator-shaped mode, I0 D0 | F01 [I1 rendered] D1 [I1 rest]: 16 patches a frame,
  # 80 + 48 + 16 x 3 + 48 + 80 = 304 tokens, every segment full.
  c = tiny_config(store, image_size=SIZE, length=304)
  keep = dict(rgb_first=FULL, rgb_rest=FULL, depth_first=FULL, depth_rest=FULL, flow=FULL)
  c.data.modes = dict(
    sim_step=dict(
      prob=1.0, modalities="rgb,depth,flow", frames=(2,), keep=keep, depth_before_rgb=(0.0, 1.0), rgb_evidence=(0, 1)
    )
  )
  c.data.regimes = dict(near=dict(prob=1.0, gap=(1, GAPS)))
  c.data.flow_gaps = GAPS
  c.data.rgb_evidence = rgb_evidence
  return c


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
  root = tmp_path_factory.mktemp("rgb_evidence")
  for seed in (3, 4):
    save_clip(generate_clip(seed, SyntheticConfig(size=SIZE, frames=FRAMES)), str(root / "clips" / f"clip_{seed}"))
  c = _config("", True)
  codecs = reference_codecs(c.sequence)
  with_render = preprocess(str(root / "clips"), str(root / "with"), codecs, c.sequence, flow_gaps=GAPS, rgb_render=True)
  without = preprocess(str(root / "clips"), str(root / "without"), codecs, c.sequence, flow_gaps=GAPS)
  assert with_render.written == without.written == 2
  return root, codecs


def _blocks(vocab: Vocabulary, out: dict):
  """[(modality, slot, patch, supervised, value ids)] of a built sequence, in order."""
  tokens, pos, types, w = out["tokens"], out["positions"], out["modality"], out["loss_weights"]
  blocks, i = [], 0
  while i < len(tokens):
    m = vocab.modalities[(int(types[i]) - 1) // 2]
    n = vocab.specs[m].n_codes
    patch = int(pos[i, 1]) * vocab.grid + int(pos[i, 0])
    blocks.append((m, int(pos[i, 2]), patch, bool(w[i + 1 : i + 1 + n].all()), tokens[i + 1 : i + 1 + n]))
    assert not w[i + 1 : i + 1 + n].any() or w[i + 1 : i + 1 + n].all()
    i += 1 + n
  return blocks


def test_store_holds_gammas_render_through_the_codec(stores):
  root, codecs = stores
  store = TokenStore(str(root / "with"))
  assert store.render_gaps.tolist() == [GAPS, GAPS]
  clip = load_clip(str(root / "clips" / store.names[0]))
  arrays = fit_clip(clip, SIZE)
  t0, g = 1, 2
  cond = geometrize(
    arrays["depth"][t0],
    clip.K,
    clip.poses[t0],
    clip.poses[t0 + g],
    clip.seg[t0],
    clip.motions(t0, t0 + g),
    rgb=arrays["rgb"][t0],
  )
  [stored] = store.read([(f"rgb_render@{g}", 0, [t0])])
  ev = rgb_evidence(cond, 16, EvidenceRule())  # the default rule, the simulator's
  valid = ev.patches
  assert 0 < valid.sum() < valid.size  # the camera and objects move: some patches, not all
  np.testing.assert_array_equal(stored[0, ..., -1], valid.astype(stored.dtype))
  np.testing.assert_array_equal(stored[0, ..., :-1], codecs["rgb"].encode(ev.image[None])[0])
  # The rule is part of the store's plan (a store rendered under another rule does not match).
  assert store.modalities["rgb_render"]["rule"] == EvidenceRule().as_dict()


def test_sequences_give_rendered_codes_as_evidence_and_supervise_the_rest(stores):
  root, _ = stores
  c = _config(str(root / "with"), True)
  recipe = SequenceRecipe.from_config(c)
  store = TokenStore(str(root / "with"))
  builder = SequenceBuilder(store, recipe, seed=0)
  vocab = recipe.vocab
  seen_evidence = 0
  for index in range(6):
    clip = index % 2
    plan = builder.plan(0, index, clip)
    out = builder.build(plan, clip)
    assert len(out["tokens"]) == 304
    blocks = _blocks(vocab, out)
    src, tgt, gap = builder.rgb_evidence_pair(plan, clip)
    [render] = store.read([(f"rgb_render@{gap}", clip, [int(plan.frames[src])])])
    render = render[0].reshape(vocab.num_patches, -1)
    valid = np.flatnonzero(render[:, -1] == 1)
    target_rgb = [(i, b) for i, b in enumerate(blocks) if b[0] == "rgb" and b[1] == tgt]
    given = [(i, b) for i, b in target_rgb if not b[3]]
    drawn = [(i, b) for i, b in target_rgb if b[3]]
    # Evidence = exactly the valid patches, with the rendered codes; targets = the others.
    assert sorted(b[2] for _, b in given) == sorted(valid.tolist())
    assert sorted(b[2] for _, b in given + drawn) == list(range(vocab.num_patches))
    for _, b in given:
      want = vocab.np_value_base[vocab.modality_index["rgb"], :4] + render[b[2], :4]
      np.testing.assert_array_equal(b[4], want)
    # Order: flow into the target, the rendered RGB, the target depth, the RGB holes.
    kinds = [("ev" if not b[3] else b[0]) for b in blocks if b[1] == tgt]
    first = {k: kinds.index(k) for k in set(kinds)}
    if given:
      assert first["flow"] < first["ev"] < first["depth"]
      assert max(i for i, _ in given) < min(i for i, b in enumerate(blocks) if b[0] == "depth" and b[1] == tgt)
    if drawn:
      assert min(i for i, _ in drawn) > max(i for i, b in enumerate(blocks) if b[0] == "depth" and b[1] == tgt)
    seen_evidence += len(given)
  assert seen_evidence > 0


def test_evidence_queries_count_the_holes_next_to_rendered_patches(stores):
  from data_pipeline.recipe_stats import _next_to, evidence_queries

  # _next_to: the 8-neighbourhood on a 4x4 raster grid.
  assert _next_to(np.arange(16), np.array([5]), 4).reshape(4, 4).tolist() == [
    [True, True, True, False],
    [True, True, True, False],
    [True, True, True, False],
    [False, False, False, False],
  ]
  root, _ = stores
  store = TokenStore(str(root / "with"))
  builder = SequenceBuilder(store, SequenceRecipe.from_config(_config(str(root / "with"), True)), seed=0)
  stats = evidence_queries(builder, samples=6, epoch=0)
  # Independently: every pair's render validity on the 4x4 grid, the other patches asked.
  grid, near, asked, rendered, count = 4, 0, 0, 0, 0
  for index in range(6):
    clip = int(builder.usable_clips[index % len(builder.usable_clips)])
    plan = builder.plan(0, index, clip)
    src, _, gap = builder.rgb_evidence_pair(plan, clip)
    [render] = store.read([(f"rgb_render@{gap}", clip, [int(plan.frames[src])])])
    valid = render[0, ..., -1].reshape(grid, grid) == 1
    if not valid.any():
      continue
    count += 1
    rendered += int(valid.sum())
    grown = np.pad(valid, 1)
    grown = np.any([np.roll(np.roll(grown, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
    near += int((grown[1:-1, 1:-1] & ~valid).sum())
    asked += int((~valid).sum())
  assert count > 0 and stats["share_with_evidence"] == count / 6
  assert stats["evidence_patches"] == pytest.approx(rendered / count)
  assert stats["target_queries"] == pytest.approx(asked / count)
  assert stats["queries_next_to_evidence"] == pytest.approx(near / count)
  assert 0 < stats["query_share_next_to_evidence"] <= 1


def test_without_rgb_evidence_sequences_are_unchanged(stores):
  # The paper pathway's training data: bit-identical whether or not the store holds renders.
  root, _ = stores
  a = SequenceBuilder(TokenStore(str(root / "with")), SequenceRecipe.from_config(_config("", False)), seed=0)
  b = SequenceBuilder(TokenStore(str(root / "without")), SequenceRecipe.from_config(_config("", False)), seed=0)
  for index in range(4):
    pa, pb = a.plan(0, index, index % 2), b.plan(0, index, index % 2)
    oa, ob = a.build(pa, index % 2), b.build(pb, index % 2)
    for k in oa:
      np.testing.assert_array_equal(oa[k], ob[k])


def test_rgb_evidence_without_renders_in_the_store_is_a_clear_error(stores):
  root, _ = stores
  with pytest.raises(ValueError, match="no rgb_render arrays"):
    SequenceBuilder(TokenStore(str(root / "without")), SequenceRecipe.from_config(_config("", True)), seed=0)


def test_with_rgb_evidence_split_keeps_every_patch_once():
  n = 4
  idx = np.array([3, 0, 2, 1])
  render = np.zeros((4, n + 1), np.int64)
  render[:, :n] = 7
  render[[0, 2], -1] = 1
  segments = [
    ("rgb", 0, np.arange(4), np.zeros((4, n)), False),
    ("flow", 1, np.arange(4), np.zeros((4, 2)), True),
    ("depth", 1, np.arange(4), np.zeros((4, 2)), True),
    ("rgb", 1, idx, np.ones((4, n)), True),
  ]
  out = with_rgb_evidence(segments, 1, render)
  assert [(s[0], s[1], s[4]) for s in out] == [
    ("rgb", 0, False),
    ("flow", 1, True),
    ("rgb", 1, False),
    ("depth", 1, True),
    ("rgb", 1, True),
  ]
  assert out[2][2].tolist() == [0, 2] and (out[2][3] == 7).all()  # rendered codes, plan order
  assert out[4][2].tolist() == [3, 1] and (out[4][3] == 1).all()  # true codes on the others
  # No valid patch: the segments are returned as they were.
  render[:, -1] = 0
  assert with_rgb_evidence(segments, 1, render) is segments


def test_mode_rgb_evidence_needs_a_full_target_rgb_segment():
  c = _config("", True)
  c.data.modes.sim_step.keep.rgb_rest = (0.5, 1.0)
  with pytest.raises(ValueError, match="every RGB patch"):
    SequenceRecipe.from_config(c)


def test_geometrize_targets_equals_geometrize_per_target():
  # The store's renders build a frame's geometry once for all its targets: same output.
  from geometry.geometrizer import geometrize_targets

  clip = generate_clip(5, SyntheticConfig(size=SIZE, frames=FRAMES))
  targets = [(clip.poses[u], clip.motions(0, u)) for u in (1, 3)]
  many = geometrize_targets(clip.depth[0], clip.K, clip.poses[0], targets, clip.seg[0], rgb=clip.rgb[0])
  quick = geometrize_targets(clip.depth[0], clip.K, clip.poses[0], targets, clip.seg[0], rgb=clip.rgb[0], flow=False)
  for (pose, motions), a, b in zip(targets, many, quick):
    one = geometrize(clip.depth[0], clip.K, clip.poses[0], pose, clip.seg[0], motions, rgb=clip.rgb[0])
    for field in ("flow", "flow_valid", "depth", "depth_valid", "hit_kind", "hit_label", "rgb", "rgb_valid"):
      np.testing.assert_array_equal(getattr(a, field), getattr(one, field), err_msg=field)
    np.testing.assert_array_equal(b.rgb, one.rgb)
    assert not b.flow_valid.any() and not b.flow.any()


@pytest.mark.parametrize("spec", ["quickstart.py:rollout", "quickstart.py:simulate", "rollout_world.py:s"])
def test_simulator_evidence_rule_matches_the_training_store(spec):
  # The simulator must cut evidence exactly as the store's renders were cut for training.
  from experiments import cli

  c = cli.load_config_file(f"experiments/configs/{spec}")
  d, s = c.pretrain.data, c.simulator
  assert d.rgb_evidence and s.rgb_evidence == "geometry" and s.composite == "observed"
  assert (s.rgb_gap_px, s.rgb_depth_jump) == (d.rgb_gap_px, d.rgb_depth_jump)


def test_rgb_rows_table_reads_each_rows_aggregate(tmp_path):
  import json

  from experiments import rgb_rows

  aggs = []
  for name, psnr in (("paper", 17.0), ("full", 21.5)):
    agg = {"psnr": psnr, "lpips": 0.5, "by_group": {"nvs": {"psnr": psnr + 1, "covisible_psnr": 30.0}}}
    (tmp_path / name).mkdir()
    (tmp_path / name / "aggregate.json").write_text(json.dumps(agg))
    aggs.append((name, rgb_rows.load(str(tmp_path / name))))
  t = rgb_rows.table(aggs)
  assert t["all"]["full"] == {"psnr": 21.5, "lpips": 0.5}
  assert t["nvs"]["paper"] == {"psnr": 18.0, "covisible_psnr": 30.0}
  md = rgb_rows.markdown(t)
  assert "| full | 21.500 | 0.500 |" in md and "**nvs**" in md
  with pytest.raises(ValueError, match="NAME=EVAL_DIR"):
    rgb_rows._named(["no-equals-sign"])
  with pytest.raises(ValueError, match="no aggregate.json"):
    rgb_rows._named([f"x={tmp_path}"])


def test_renders_fit_intrinsics_and_labels_as_the_frames_are_fitted():
  # A non-square clip: K and the labels must follow fit_clip's crop and resize exactly.
  from data_pipeline.preprocess import fit_nearest
  from data_pipeline.rgb_render import fit_intrinsics

  K = np.array([[50.0, 0, 47.5], [0, 50.0, 31.5], [0, 0, 1]])
  fitted = fit_intrinsics(K, (64, 96), 32)
  point = np.array([0.3, -0.2, 2.0])
  uv = (K @ point)[:2] / point[2]
  uv_fit = (fitted @ point)[:2] / point[2]
  # Crop 16 columns off the left, then halve: pixel centres map by (x + 0.5) * s - 0.5.
  np.testing.assert_allclose(uv_fit, [(uv[0] - 16 + 0.5) * 0.5 - 0.5, (uv[1] + 0.5) * 0.5 - 0.5])
  depth = np.arange(64 * 96, dtype=np.float32).reshape(1, 64, 96)
  labels = depth.astype(np.int32)
  np.testing.assert_array_equal(fit_nearest(labels, 32), fit_nearest(depth, 32).astype(np.int32))
  assert fit_nearest(labels, 32).dtype == np.int32
