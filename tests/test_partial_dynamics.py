"""Partial dynamics on a tiny untrained Psi with the reference codecs at 64 px, on a MuJoCo
collision clip: flow and sparse depth evidence exactly where motion is known (a subset of
labels, point prompts), the rest of the flow sampled and decoded, labels moved by it,
determinism, and the errors the API promises."""

import numpy as np
import pytest

from data_pipeline.synthetic import SyntheticConfig, generate_clip
from geometry.conditioning import HIT_SURFACE
from p3sim_jax.sequence import parse
from p3sim_jax.simulator import PartialItem, check_frame
from p3sim_jax.simulator.amodal import amodal_step, orbit_poses
from p3sim_jax.simulator.partial import PartialDynamics, splat_labels
from p3sim_jax.simulator.types import PointPrompt
from tests.fixtures import tiny_sim

SIZE = tiny_sim.SIZE


@pytest.fixture(scope="module")
def pd():
  return PartialDynamics(tiny_sim.tiny_simulator())


@pytest.fixture(scope="module")
def vocab(pd):
  return pd.sim.vocab


@pytest.fixture(scope="module")
def clip():
  return generate_clip(4, SyntheticConfig(size=SIZE, frames=3), family="collision")


@pytest.fixture(scope="module")
def src(clip):
  return check_frame(clip.rgb[0], clip.depth[0], clip.K, clip.poses[0], clip.seg[0])


@pytest.fixture(scope="module")
def step(pd, clip, src):
  known = {0: np.eye(4), 1: clip.motions(0, 1)[1]}  # only the thrown object's motion
  return pd.step(src, clip.poses[1], known, key=5)  # one row: the one compiled sampler shape of these tests


def test_evidence_is_exactly_where_motion_is_known(step, src, vocab):
  unknown = ~np.isin(src.seg, [0, 1])
  assert unknown.sum() > 50  # objects whose motion is not given are in view
  assert not (step.flow_known & unknown).any()  # no flow on them
  assert step.flow_known[np.isin(src.seg, [0, 1])].mean() > 0.5
  cond = step.conditioning
  hit = cond.hit_label[cond.depth_valid]
  assert np.isin(hit, [0, 1]).all() and (cond.hit_kind[cond.depth_valid] == HIT_SURFACE).all()
  g = vocab.grid
  flow_ev = step.flow_known.reshape(g, 16, g, 16).all(axis=(1, 3))
  np.testing.assert_array_equal(step.prompt.flow_evidence, flow_ev)
  ev = parse(vocab, step.prompt.prompt.evidence.tokens)
  np.testing.assert_array_equal(ev.present.get(("flow", 1), np.zeros((g, g), bool)), flow_ev)
  np.testing.assert_array_equal(ev.present[("depth", 1)], cond.patch_valid(16, "depth"))
  # Queries: flow on every other patch, then the missing depth, then all of the RGB.
  c = step.prompt.counts
  assert c["flow_query"] == g * g - flow_ev.sum() > 0 and c["rgb_query"] == g * g
  q = step.prompt.prompt.query
  ptr = q.tokens[q.tokens >= 0]
  mods = vocab.np_modality_of_id[ptr]
  nf, nd = c["flow_query"], c["depth_query"]
  assert np.all(mods[:nf] == vocab.modality_index["flow"]) and np.all(
    mods[nf : nf + nd] == vocab.modality_index["depth"]
  )
  assert np.all(mods[nf + nd :] == vocab.modality_index["rgb"])


def test_sampled_flow_decodes_and_given_flow_is_exact(step, pd, vocab):
  s = step.samples
  assert step.flow.shape == (1, SIZE, SIZE, 2) and np.all(np.isfinite(step.flow))
  np.testing.assert_array_equal(
    step.flow[:, step.flow_known],
    np.broadcast_to(step.conditioning.flow[step.flow_known], (1, step.flow_known.sum(), 2)),
  )
  grid = s.code_grid(vocab, "flow", 1)
  assert np.all(grid >= 0)  # evidence + sampled: every patch
  decoded = pd.sim.decode("flow", grid)
  free = ~step.flow_known
  np.testing.assert_allclose(step.flow[:, free], decoded[:, free], atol=1e-6)
  assert (
    step.rgb.shape == (1, SIZE, SIZE, 3) and step.depth.shape == (1, SIZE, SIZE) and step.seg.shape == (1, SIZE, SIZE)
  )


def test_same_key_same_future(pd, clip, src, step):
  known = {0: np.eye(4), 1: clip.motions(0, 1)[1]}
  again = pd.step(src, clip.poses[1], known, key=5)
  np.testing.assert_array_equal(again.rgb, step.rgb)
  np.testing.assert_array_equal(again.flow, step.flow)
  other = pd.step(src, clip.poses[1], known, key=6)  # another future
  assert not np.array_equal(other.rgb, step.rgb) and not np.array_equal(other.flow, step.flow)
  np.testing.assert_array_equal(other.flow[:, step.flow_known], step.flow[:, step.flow_known])  # the given part stays


def test_batch_equals_separate_steps(pd, clip, src, step):
  # known object motion; unknown object motion with a point prompt (each sampled on its own
  # with the same key in the fixture and below): one sampler call, each item as its single step
  known = {0: np.eye(4), 1: clip.motions(0, 1)[1]}
  yx = np.argwhere(src.seg == 1)[0]
  points = PointPrompt(np.array([[yx[1], yx[0]]], np.float64), np.array([[0.05, 0.0, 0.0]]))
  items = [PartialItem(src, clip.poses[1], known, key=5), PartialItem(src, clip.poses[2], {}, points, key=8)]
  outs = pd.step_many(items)
  singles = [step, pd.step(src, clip.poses[2], {}, points, key=8)]
  for got, want in zip(outs, singles, strict=True):
    np.testing.assert_array_equal(got.samples.tokens, want.samples.tokens)
    np.testing.assert_array_equal(got.prompt.prompt.evidence.tokens, want.prompt.prompt.evidence.tokens)
    np.testing.assert_allclose(got.samples.logprobs, want.samples.logprobs, rtol=1e-6, atol=1e-6)
    # the codecs' floats of a 2-frame batch and of 1 may round differently in the last bit
    np.testing.assert_allclose(got.rgb, want.rgb, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(got.depth, want.depth, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.flow, want.flow, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(got.flow_known, want.flow_known)
    np.testing.assert_array_equal(got.seg, want.seg)
    assert got.timings["batch"] == 2 and want.timings["batch"] == 1
  assert outs[0].samples.tokens.tobytes() != outs[1].samples.tokens.tobytes()
  with pytest.raises(ValueError, match="item 1 of the batch: .*not in the source labels"):
    pd.step_many([items[0], PartialItem(src, clip.poses[1], {99: np.eye(4)})])


def test_point_prompt_moves_its_patch(pd, clip, src):
  rows, cols = np.nonzero(src.seg == 2)
  r, c = int(rows[len(rows) // 2]), int(cols[len(cols) // 2])
  d = np.array([0.1, -0.05, 0.02])
  out = pd.step(src, clip.poses[0], {}, PointPrompt(np.array([[c, r]], float), d[None]), key=1)
  assert out.prompt.flow_evidence[r // 16, c // 16]
  X = np.linalg.inv(src.K) @ np.array([c, r, 1.0]) * src.depth[r, c]
  X = src.pose[:3, :3] @ X + src.pose[:3, 3] + d
  cam = src.pose[:3, :3].T @ (X - src.pose[:3, 3])
  uv = src.K @ cam
  np.testing.assert_allclose(out.flow[0, r, c], uv[:2] / uv[2] - [c, r], atol=1e-3)
  assert out.flow_known[r, c] and np.abs(out.flow[0, r, c]).max() > 0.5


def test_splat_labels_moves_and_occludes():
  seg = np.zeros((8, 8), np.int32)
  seg[2:4, 2:4] = 1
  depth = np.full((8, 8), 5.0)
  depth[2:4, 2:4] = 1.0
  flow = np.zeros((8, 8, 2), np.float32)
  flow[2:4, 2:4] = [3.0, 1.0]
  out = splat_labels(seg, depth, flow)
  assert (out[3:5, 5:7] == 1).all() and out[2, 2] == 0
  assert (splat_labels(seg, depth, flow, gap_px=1) == out).all()  # no crack to close


def test_splat_labels_closes_cracks_between_parting_patches():
  seg = np.zeros((12, 12), np.int32)
  seg[3:9, 3:9] = 2
  depth = np.full((12, 12), 5.0)
  depth[3:9, 3:9] = 1.0
  flow = np.zeros((12, 12, 2), np.float32)
  flow[3:9, 6:9, 0] = 1.0  # the object's right half moves one pixel: column 6 is a crack
  cracked = splat_labels(seg, depth, flow)
  assert (cracked[3:9, 6] == 0).all()
  closed = splat_labels(seg, depth, flow, gap_px=1)
  assert (closed[3:9, 3:10] == 2).all() and (closed[:, :3] == 0).all() and (closed[:, 10:] == 0).all()


def test_clear_errors(pd, clip, src):
  pose = clip.poses[1]
  with pytest.raises(ValueError, match="not in the source labels"):
    pd.step(src, pose, {99: np.eye(4)})
  with pytest.raises(ValueError, match="outside"):
    pd.step(src, pose, {}, PointPrompt(np.array([[SIZE + 3.0, 2.0]]), np.zeros((1, 3))))
  with pytest.raises(ValueError, match="deformable"):
    pd.step(src, pose, {2: np.eye(4)}, deformable=(2,))
  bad = np.eye(4)
  bad[0, 0] = 2.0
  with pytest.raises(ValueError, match="known"):
    pd.step(src, pose, {1: bad})
  with pytest.raises(ValueError, match=r"\(N, 2\)"):
    pd.step(src, pose, {}, PointPrompt(np.zeros((2, 3)), np.zeros((2, 3))))


def test_amodal_removes_the_object_from_the_evidence(pd, src, vocab):
  label = int(np.bincount(src.seg.ravel())[1:].argmax() + 1)  # the largest object
  out = amodal_step(pd, src, label, key=2, num_samples=1)
  removed = src.seg == label
  np.testing.assert_array_equal(out.removed, removed)
  g = vocab.grid
  touching = removed.reshape(g, 16, g, 16).any(axis=(1, 3))
  np.testing.assert_array_equal(out.hidden_patches, touching)
  ev = parse(vocab, out.step.prompt.prompt.evidence.tokens)
  np.testing.assert_array_equal(ev.present[("rgb", 0)], ~touching)  # no patch showing the object
  np.testing.assert_array_equal(ev.present[("depth", 0)], ~touching)
  assert ev.present[("flow", 1)].all()  # same view, static scene: zero flow everywhere
  assert not (out.step.conditioning.depth_valid & removed).any()  # nothing is seen through it
  assert out.step.prompt.counts["depth_query"] >= touching.sum() and out.step.prompt.counts["flow_query"] == 0
  assert (out.step.seg[0][removed] != label).all()
  with pytest.raises(ValueError, match="background"):
    amodal_step(pd, src, 0)
  with pytest.raises(ValueError, match="not in the source labels"):
    amodal_step(pd, src, 77)


def test_orbit_poses_turn_about_the_centre(src):
  centre = np.array([0.2, -0.1, 0.3])
  poses = orbit_poses(src.pose, centre, [0.0, 30.0, -45.0])
  np.testing.assert_allclose(poses[0], src.pose, atol=1e-12)
  d0 = np.linalg.norm(src.pose[:3, 3] - centre)
  for p in poses:
    np.testing.assert_allclose(np.linalg.norm(p[:3, 3] - centre), d0)
    np.testing.assert_allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-12)
    # The centre stays at the same place in the image.
    a = src.pose[:3, :3].T @ (centre - src.pose[:3, 3])
    b = p[:3, :3].T @ (centre - p[:3, 3])
    np.testing.assert_allclose(a, b, atol=1e-9)
