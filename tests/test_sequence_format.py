"""The pointer-value language: id table, serialize/parse round trip, positions, weights, prompts."""

import numpy as np
import pytest

from p3sim_jax.sequence import PAD_ID, Segment, Vocabulary, build_prompt, parse, serialize

PAPER = dict(
  image_size=256, patch_size=16, max_frames=4, modalities={"rgb": (4, 64000), "depth": (2, 64000), "flow": (2, 64000)}
)


@pytest.fixture(scope="module", params=["per_modality", "per_code"])
def vocab(request):
  return Vocabulary(
    image_size=64,
    patch_size=16,
    max_frames=3,
    value_ids=request.param,
    modalities={"rgb": (4, 50), "depth": (2, 30), "flow": (2, 40)},
    vocab_multiple=64,
  )


def random_segments(vocab, rng):
  segs = []
  for m, slot in [("rgb", 0), ("depth", 0), ("flow", 1), ("rgb", 1), ("depth", 2), ("rgb", 2)]:
    spec = vocab.specs[m]
    keep = rng.random((vocab.grid, vocab.grid)) < 0.6
    segs.append(
      Segment(
        m,
        slot,
        rng.integers(0, spec.codebook_size, (vocab.grid, vocab.grid, spec.n_codes)),
        order=rng.permutation(vocab.num_patches),
        keep=keep,
      )
    )
  return segs


def test_paper_table_sizes():
  v = Vocabulary(**PAPER, vocab_multiple=128)
  assert v.num_patches == 256
  assert v.pointer_range == (1, 1 + 256 * (4 + 4 + 3))  # rgb, depth 4 slots; flow 3
  assert v.num_used_ids == 1 + 256 * 11 + 3 * 64000
  assert v.vocab_size % 128 == 0 and v.vocab_size >= v.num_used_ids
  assert v.num_token_types == 7 and v.position_ranges == {"x": 16, "y": 16, "t": 4, "c": 11}
  # docs/design.md §4: 2 RGB frames + 1 depth + 1 flow = 4096 tokens.
  assert 2 * 256 * v.tokens_per_patch("rgb") + 256 * (v.tokens_per_patch("depth") + v.tokens_per_patch("flow")) == 4096
  assert "rgb pointers" in v.describe()


def test_id_ranges_are_disjoint(vocab):
  owner = np.zeros(vocab.vocab_size, np.int32)
  spans = [(1, vocab.pointer_range[1])]
  for m in vocab.modalities:
    codes = range(vocab.specs[m].n_codes) if vocab.value_ids == "per_code" else [0]
    spans += [vocab.value_range(m, j) for j in codes]
  for lo, hi in spans:
    owner[lo:hi] += 1
  assert owner.max() == 1 and owner[PAD_ID] == 0
  assert owner.sum() == vocab.num_used_ids - 1
  ids = {
    vocab.pointer_id(m, s, p)
    for m in vocab.modalities
    for s in range(vocab.first_slot(m), vocab.max_frames)
    for p in range(vocab.num_patches)
  }
  assert len(ids) == vocab.pointer_range[1] - vocab.pointer_range[0]


def test_round_trip(vocab):
  rng = np.random.default_rng(0)
  segs = random_segments(vocab, rng)
  seq = serialize(vocab, segs)
  assert seq.tokens.dtype == np.int32 and seq.positions.shape == (seq.tokens.size, 4)
  expected_len = sum(int(s.keep.sum()) * vocab.tokens_per_patch(s.modality) for s in segs)
  assert seq.tokens.size == expected_len
  parsed = parse(vocab, seq.tokens)
  for s in segs:
    key = (s.modality, s.slot)
    np.testing.assert_array_equal(parsed.present[key], s.keep)
    want = np.where(s.keep[..., None], s.codes, -1)
    np.testing.assert_array_equal(parsed.codes[key], want)
    np.testing.assert_array_equal(parsed.order[key], s.patches(vocab))
  assert set(parsed.codes) == {(s.modality, s.slot) for s in segs}


def test_positions_types_and_weights(vocab):
  rng = np.random.default_rng(1)
  segs = random_segments(vocab, rng)
  seq = serialize(vocab, segs)
  o = 0
  for s in segs:
    n = vocab.specs[s.modality].n_codes
    for p in s.patches(vocab):
      blk = slice(o, o + 1 + n)
      x, y = p % vocab.grid, p // vocab.grid
      np.testing.assert_array_equal(seq.positions[blk, 0], x)
      np.testing.assert_array_equal(seq.positions[blk, 1], y)
      np.testing.assert_array_equal(seq.positions[blk, 2], s.slot)
      np.testing.assert_array_equal(
        seq.positions[blk, 3], [vocab.channel(s.modality, None)] + [vocab.channel(s.modality, j) for j in range(n)]
      )
      assert seq.tokens[o] == vocab.pointer_id(s.modality, s.slot, p)
      assert seq.modality[o] == vocab.pointer_type(s.modality)
      assert (seq.modality[o + 1 : o + 1 + n] == vocab.value_type(s.modality)).all()
      # pointers never supervised; values only outside the first frame slot
      assert seq.loss_weights[o] == 0
      assert (seq.loss_weights[o + 1 : o + 1 + n] == float(s.slot >= 1)).all()
      o += 1 + n
  assert o == seq.tokens.size
  r = vocab.position_ranges
  assert seq.positions[:, 3].max() < r["c"] and seq.positions[:, 2].max() < r["t"]


def test_parse_rejects_malformed(vocab):
  rng = np.random.default_rng(2)
  seq = serialize(vocab, random_segments(vocab, rng)[:2])
  with pytest.raises(ValueError, match="values, expected"):
    parse(vocab, seq.tokens[:-1])  # truncated last block
  parsed = parse(vocab, seq.tokens[:-1], allow_partial=True)
  assert parsed.present[("depth", 0)].sum() == int(np.asarray(parse(vocab, seq.tokens).present[("depth", 0)]).sum()) - 1
  bad = seq.tokens.copy()
  bad[1] = vocab.value_range("depth", 0)[0]  # an rgb pointer followed by a depth value
  with pytest.raises(ValueError, match="not a rgb code-0 value"):
    parse(vocab, bad)
  with pytest.raises(ValueError, match="start with a pointer"):
    parse(vocab, seq.tokens[1:])
  with pytest.raises(ValueError, match="outside the vocabulary"):
    parse(vocab, np.array([vocab.vocab_size + 5]))


def test_serialize_validates(vocab):
  codes = np.zeros((vocab.grid, vocab.grid, 4), np.int64)
  codes[0, 0, 1] = vocab.specs["rgb"].codebook_size  # one past the codebook
  with pytest.raises(ValueError, match="outside"):
    serialize(vocab, [Segment("rgb", 0, codes)])
  with pytest.raises(ValueError, match="slot"):
    serialize(vocab, [Segment("flow", 0, np.zeros((vocab.num_patches, 2), np.int64))])  # flow into slot 0
  with pytest.raises(ValueError, match="codes must be"):
    serialize(vocab, [Segment("depth", 1, np.zeros((vocab.num_patches, 3), np.int64))])


def test_prompt_query_plan(vocab):
  rng = np.random.default_rng(3)
  ev = random_segments(vocab, rng)[:3]
  order = rng.permutation(vocab.num_patches)
  prompt = build_prompt(vocab, ev, [Segment("depth", 1, order=order)])
  np.testing.assert_array_equal(prompt.evidence.tokens, serialize(vocab, ev).tokens)
  q = prompt.query
  n = vocab.specs["depth"].n_codes
  assert q.tokens.shape == (vocab.num_patches * (1 + n),)
  blocks = q.tokens.reshape(-1, 1 + n)
  np.testing.assert_array_equal(blocks[:, 0], vocab.pointer_id("depth", 1, order))
  assert (blocks[:, 1:] == -1).all()
  lo = q.value_lo.reshape(-1, 1 + n)
  hi = q.value_hi.reshape(-1, 1 + n)
  for j in range(n):
    assert (lo[:, 1 + j] == vocab.value_range("depth", j)[0]).all()
    assert (hi[:, 1 + j] == vocab.value_range("depth", j)[1]).all()
  # Filling the plan with in-range values yields a sequence that parses to the query's patches.
  filled = np.where(q.tokens >= 0, q.tokens, q.value_lo + rng.integers(0, 30, q.tokens.shape))
  parsed = parse(vocab, np.concatenate([prompt.evidence.tokens, filled]))
  assert parsed.present[("depth", 1)].all()
