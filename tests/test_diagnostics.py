"""Diagnostics of whether Psi uses its conditioning: the copy prior, teacher forcing of the
simulator's step prompts, the splits, and `experiments.diagnose` end to end.

One tiny randomly initialised Psi (64 px, 16 patches, codebook 64) saved as a pretraining
checkpoint is shared by every test; the codecs are data_pipeline's reference codecs.
"""

import json
import os

import jax
import numpy as np
import pytest

from data_pipeline.clip_format import save_clip
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.synthetic.heldout import CASE_OVERRIDES
from p3sim_jax.eval.copy_prior import carry_sources, copy_prior, fit_eps, log_prob
from p3sim_jax.eval.synthetic import covisibility

SIZE, PATCH, CODEBOOK = 64, 16, 64
G = SIZE // PATCH


# ---------------------------------------------------------------------------- copy prior
def _flow(dx=0.0, dy=0.0, valid=None):
  flow = np.zeros((SIZE, SIZE, 2), np.float32)
  flow[..., 0], flow[..., 1] = dx, dy
  return flow, np.ones((SIZE, SIZE), bool) if valid is None else valid


def test_copy_prior_pure_translation_by_one_patch_and_fallback():
  src = np.arange(G * G * 2, dtype=np.int32).reshape(G, G, 2)
  cp = copy_prior(src, *_flow(dx=PATCH), PATCH)
  # Column c >= 1 of the target is carried from column c - 1; column 0 gets no landing: fallback.
  np.testing.assert_array_equal(cp.codes[:, 1:], src[:, :-1])
  np.testing.assert_array_equal(cp.codes[:, 0], src[:, 0])
  assert cp.carried[:, 1:].all() and not cp.carried[:, 0].any()
  assert (cp.votes[:, 1:] == PATCH * PATCH).all() and (cp.votes[:, 0] == 0).all()
  # Downward by one patch: rows shift instead.
  cp = copy_prior(src, *_flow(dy=PATCH), PATCH)
  np.testing.assert_array_equal(cp.codes[1:], src[:-1])
  assert not cp.carried[0].any()
  # No valid flow at all: the copy is the source frame itself.
  cp = copy_prior(src, *_flow(dx=PATCH, valid=np.zeros((SIZE, SIZE), bool)), PATCH)
  np.testing.assert_array_equal(cp.codes, src)
  assert not cp.carried.any()


def test_copy_prior_ties_go_to_the_lowest_patch_and_rounding_is_half_up():
  flow, valid = _flow(valid=np.zeros((SIZE, SIZE), bool))
  valid[:PATCH, : 2 * PATCH] = True  # source patches 0 and 1
  flow[:PATCH, PATCH : 2 * PATCH, 0] = -PATCH  # patch 1 lands on patch 0, patch 0 stays
  s = carry_sources(flow, valid, PATCH)
  assert s.source_patch[0, 0] == 0 and s.votes[0, 0] == PATCH * PATCH  # a tie: the lowest index wins
  assert not s.carried[0, 1] and s.source_patch[0, 1] == 1  # nothing lands on patch 1: fallback
  valid[0, 0] = False  # one pixel fewer from patch 0: patch 1 wins
  assert carry_sources(flow, valid, PATCH).source_patch[0, 0] == 1
  # Rounding: +0.5 px rounds up (the last column of patch 0 lands in patch 1); -0.5 px also
  # rounds up (stays); landings outside the image are dropped.
  flow, valid = _flow(dx=0.5, valid=np.zeros((SIZE, SIZE), bool))
  valid[:, PATCH - 1] = True
  s = carry_sources(flow, valid, PATCH)
  assert s.carried[:, 1].all() and (s.source_patch[:, 1] == np.arange(G) * G).all() and not s.carried[:, 0].any()
  flow[..., 0] = -0.5
  assert carry_sources(flow, valid, PATCH).carried[:, 0].all()
  flow, valid = _flow(dx=SIZE)
  assert not carry_sources(flow, valid, PATCH).carried.any()
  with pytest.raises(ValueError, match="flow_valid"):
    carry_sources(flow, valid.astype(np.uint8), PATCH)
  with pytest.raises(ValueError, match="source_codes"):
    copy_prior(np.zeros((G, G + 1, 2), np.int32), flow, valid, PATCH)


def test_copy_prior_eps_is_the_maximum_likelihood_and_its_nll_is_the_mean_nll():
  rng = np.random.default_rng(0)
  V = CODEBOOK
  pred = rng.integers(0, V, 4000)
  true = np.where(rng.random(4000) < 0.3, pred, rng.integers(0, V, 4000))
  correct = int((pred == true).sum())
  fit = fit_eps(correct, len(true), V)
  acc = correct / len(true)
  assert fit["acc"] == pytest.approx(acc)
  assert fit["eps"] == pytest.approx((1 - acc) * V / (V - 1))
  mean_nll = lambda eps: float(-log_prob(pred, true, eps, V).mean())
  assert fit["nll"] == pytest.approx(mean_nll(fit["eps"]), rel=1e-12)
  assert all(fit["nll"] < mean_nll(fit["eps"] + d) for d in (-0.05, -1e-3, 1e-3, 0.05))
  # Limits: a perfect copy costs nothing; at or below chance the prior is uniform.
  assert fit_eps(10, 10, V) == {"acc": 1.0, "eps": 0.0, "nll": 0.0}
  low = fit_eps(1, 10 * V, V)
  assert low["eps"] == 1.0 and low["nll"] == pytest.approx(np.log(V))
  assert np.isnan(fit_eps(0, 0, V)["nll"])
  with pytest.raises(ValueError):
    fit_eps(5, 4, V)


# -------------------------------------------------------------------------- the model
def _pretrain_config():
  from experiments.configs import common_sequence as cs
  from experiments.configs import tiny

  c = tiny.get_config()
  c.sequence = cs.sequence_config(image_size=SIZE, length=256, max_frames=3, codebook_size=CODEBOOK)
  c.model.vocab_size, c.model.num_token_types = cs.vocab_fields(c.sequence)
  c.model.update(dict(d_model=32, num_layers=1, num_heads=2, head_dim=16, mlp_dim=64, attention="xla", remat="none"))
  c.model.compute_dtype = "float32"  # tight equivalences
  return c


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  """A pretraining workdir: one checkpoint of a random tiny Psi and the run's config.json."""
  from p3sim_jax import parallel
  from p3sim_jax.train import run_config
  from p3sim_jax.train.checkpoint import Checkpointer
  from p3sim_jax.train.state import build

  d = tmp_path_factory.mktemp("psi")
  config = _pretrain_config()
  mesh = parallel.make_mesh(dict(data=1, fsdp=1, tensor=1), devices=jax.devices()[:1])
  state = build(config, mesh).init_state(3)
  # A head 100x smaller than its init: logits near 0, so the model is near uniform (NLL ~ log V).
  state["params"]["head"] = state["params"]["head"] * 0.01

  class Source:
    def get_state(self):
      return {"next_step": 0}

  ckpt = Checkpointer(str(d / "checkpoints"), keep=1, every=1, async_save=False)
  ckpt.save(7, state, Source(), force=True)
  ckpt.close()
  run_config.save(str(d), config)
  return str(d)


def _diagnose_config(workdir, clips="", out=""):
  from experiments.configs import diagnose as diagnose_config

  c = diagnose_config.get_config()
  c.workdir, c.clips, c.out = workdir, clips, out
  c.simulator.memory.resolution = 32
  c.simulator.length_bucket, c.simulator.step_bucket, c.simulator.prefill_chunk = 512, 128, 512
  c.sampler_mesh.data = 1  # one device: the mesh path has its own test (8 simulated devices share 2 cores)
  return c


@pytest.fixture(scope="module")
def sim(workdir):
  from data_pipeline.reference_codec import ReferenceCodec
  from experiments.diagnose import resolve_pretrain
  from p3sim_jax.simulator.build import build_simulator

  c = _diagnose_config(workdir)
  c.pretrain = resolve_pretrain(c)  # the run's own config.json
  sim, step = build_simulator(c, make_reference=ReferenceCodec)
  assert step == 7
  return sim


@pytest.fixture(scope="module")
def forcer(sim):
  from p3sim_jax.simulator.teacher_forcing import TeacherForcer

  return TeacherForcer.from_sampler(sim.sampler)


@pytest.fixture(scope="module")
def clip():
  return generate_clip(7, SyntheticConfig(size=SIZE, frames=4, **CASE_OVERRIDES["joint"]))


def _source(sim, clip, t=0):
  from p3sim_jax.simulator import check_frame

  return check_frame(clip.rgb[t], clip.depth[t], clip.K, clip.poses[t], clip.seg[t])


def test_teacher_forced_scores_equal_the_samplers_own_logprobs(sim, forcer, clip):
  from p3sim_jax.sampling import PAPER

  src = _source(sim, clip)
  prep = sim.prepare(src, clip.poses[1], clip.motions(0, 1), key=5)
  out = sim.step(src, clip.poses[1], clip.motions(0, 1), key=5, num_samples=2)
  np.testing.assert_array_equal(prep.prompt.prompt.evidence.tokens, out.prompt.prompt.evidence.tokens)
  res = sim.sampler.sample(prep.prompt.prompt, prep.sample_key, PAPER, num_samples=2, return_logits=True)
  np.testing.assert_array_equal(res.values, out.samples.values)  # prepare + sample == step
  answers = [{"rgb": out.rgb_codes[r], "depth": out.depth_codes[r]} for r in range(2)]
  scores = forcer.score(sim.vocab, [out.prompt, out.prompt], answers)
  for r, s in enumerate(scores):
    n = res.num_values[r]
    np.testing.assert_array_equal(s.true, res.codes[r, :n])
    np.testing.assert_allclose(-s.nll_vocab, res.logprobs[r, :n], atol=2e-4)
    logits = res.logits[r, :n].astype(np.float64)  # each value's own range (V columns)
    col = res.values[r, :n] - res.logit_starts[r, :n]
    lse = np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1)) + logits.max(-1)
    np.testing.assert_allclose(s.nll, lse - logits[np.arange(n), col], atol=2e-4)
    np.testing.assert_array_equal(s.correct, logits.argmax(-1) == col)
    assert np.all(s.nll <= s.nll_vocab + 1e-6)
  # Batching pads prompts of different lengths: a prompt alone scores the same.
  other = sim.prepare(src, clip.poses[0], None, key=6).prompt  # Gamma fills most of the target depth
  assert len(other.prompt.evidence.tokens) != len(out.prompt.prompt.evidence.tokens)
  ans = {"rgb": out.rgb_codes[0], "depth": out.depth_codes[0]}
  pair = forcer.score(sim.vocab, [other, out.prompt], [ans, ans])
  np.testing.assert_allclose(pair[1].nll, scores[0].nll, atol=1e-5)
  np.testing.assert_allclose(pair[0].nll, forcer.score(sim.vocab, other, ans)[0].nll, atol=1e-5)


def test_splits_partition_the_target_patches_and_references_are_exact(sim, forcer, clip):
  from p3sim_jax.eval.diagnostics import StepInput, Tally, diagnose_steps, patch_majority, step_table

  src = _source(sim, clip)
  motions = clip.motions(0, 3)  # 3 of the 16 target patches are mostly disoccluded
  prep = sim.prepare(src, clip.poses[3], motions, key=1)
  cov = covisibility(
    clip.K, clip.poses[0], clip.depth[0], clip.seg[0], clip.poses[3], clip.depth[3], clip.seg[3], motions
  )
  step = StepInput.from_prepared(prep, clip.rgb[3], clip.depth[3], cov, name="t0-3")
  [d] = diagnose_steps(forcer, sim.vocab, sim.codecs, [step])
  sp, P = prep.prompt, G * G
  rgb, depth = d.modality == 0, d.modality == 1
  assert rgb.sum() == 4 * P and depth.sum() == 2 * sp.counts["depth_query"] > 0
  s = d.splits
  assert not np.any(s["covisible"] & s["disoccluded"]) and np.all(s["covisible"] | s["disoccluded"])
  assert 0 < s["covisible"].sum() < len(d.nll)  # a partial case: both splits populated
  cov_patch = cov.reshape(G, PATCH, G, PATCH).sum(axis=(1, 3)) > PATCH * PATCH // 2
  np.testing.assert_array_equal(patch_majority(cov, PATCH), cov_patch)
  np.testing.assert_array_equal(s["covisible"], cov_patch.ravel()[d.patch])
  np.testing.assert_array_equal(s["gamma_empty"], ~sp.depth_evidence.ravel()[d.patch])
  assert s["gamma_empty"][depth].all()  # depth is queried only where Gamma gave none
  # The copy prior on the same tokens, recomputed from the prompt's own evidence.
  from p3sim_jax.sequence import parse

  ctx = parse(sim.vocab, sp.prompt.evidence.tokens).codes[("rgb", 0)]
  true = np.asarray(sim.codecs["rgb"].encode(clip.rgb[3][None]))[0]
  cp = copy_prior(ctx, prep.conditioning.flow, prep.conditioning.flow_valid, PATCH)
  want = (cp.codes == true).reshape(P, 4)
  np.testing.assert_array_equal(np.sort(d.copy_correct[rgb]), np.sort(want.ravel()))
  t = step_table(sim.vocab, d)
  assert t["rgb"]["all"]["tokens"] == 4 * P and t["depth"]["gamma_empty"]["tokens"] == t["depth"]["all"]["tokens"]
  assert t["rgb"]["covisible"]["tokens"] + t["rgb"]["disoccluded"]["tokens"] == 4 * P
  assert t["rgb"]["all"]["copy_acc"] == pytest.approx(want.mean())
  assert t["rgb"]["all"]["copy_nll"] == pytest.approx(fit_eps(int(want.sum()), want.size, CODEBOOK)["nll"])
  assert t["rgb"]["all"]["model_nll"] == pytest.approx(d.nll[rgb].mean())
  # Pooled over two steps, the tally sums tokens (and refits eps on the union).
  tally = Tally(sim.vocab)
  tally.add(d)
  tally.add(d, "again")
  tally.add(d, "again")
  assert tally.table("again")["rgb"]["all"]["tokens"] == 8 * P
  assert tally.table("again")["rgb"]["all"]["copy_nll"] == pytest.approx(t["rgb"]["all"]["copy_nll"])


def test_a_target_equal_to_its_source_is_copied_exactly(sim, forcer, clip):
  from p3sim_jax.eval.diagnostics import StepInput, diagnose_steps, step_table

  src = _source(sim, clip)
  prep = sim.prepare(src, clip.poses[0], None, key=2)
  [d] = diagnose_steps(forcer, sim.vocab, sim.codecs, [StepInput.from_prepared(prep, clip.rgb[0], clip.depth[0])])
  t = step_table(sim.vocab, d)
  assert t["rgb"]["all"]["copy_acc"] == 1.0 and t["rgb"]["all"]["copy_nll"] == 0.0
  assert "covisible" not in t["rgb"]  # no ground-truth covisibility given: no such split
  assert t["rgb"]["all"]["carried"] > 0.9


def test_sampler_mesh_splits_teacher_forced_prompts_over_the_devices_with_the_same_scores(sim, forcer, clip):
  import jax

  from experiments.configs import rollout as rollout_config
  from p3sim_jax.parallel import ShardingConfigError
  from p3sim_jax.simulator.build import sampler_mesh
  from p3sim_jax.simulator.teacher_forcing import TeacherForcer

  c = rollout_config.get_config()
  mesh, rules = sampler_mesh(c)  # default: rows over every device, Psi replicated
  assert dict(mesh.shape) == {"data": len(jax.local_devices()), "fsdp": 1, "tensor": 1} and len(mesh.devices.flat) == 8
  c.sampler_mesh.update(dict(data=2, fsdp=-1))
  assert dict(sampler_mesh(c)[0].shape) == {"data": 2, "fsdp": 4, "tensor": 1}
  c.sampler_mesh.update(dict(data=3, fsdp=-1))
  with pytest.raises(ShardingConfigError, match="not divisible by 3"):
    sampler_mesh(c)
  sharded = TeacherForcer(sim.sampler.graphdef, sim.sampler.params, mesh=mesh, rules=rules)
  src = _source(sim, clip)
  prompts = [sim.prepare(src, clip.poses[t % 4], clip.motions(0, t % 4), key=t).prompt for t in range(8)]
  answers = [
    {
      "rgb": np.full((G, G, sim.vocab.specs["rgb"].n_codes), t, np.int32),
      "depth": np.full((G, G, sim.vocab.specs["depth"].n_codes), t, np.int32),
    }
    for t in range(8)
  ]
  expect = forcer.score(sim.vocab, prompts, answers)
  got = sharded.score(sim.vocab, prompts, answers)  # 8 prompts: one per device
  for e, g in zip(expect, got):
    np.testing.assert_array_equal(g.true, e.true)
    np.testing.assert_allclose(g.nll, e.nll, atol=1e-5)
    np.testing.assert_allclose(g.nll_vocab, e.nll_vocab, atol=1e-5)


@pytest.mark.slow
def test_diagnose_entry_point_writes_table_png_and_json(workdir, tmp_path, capsys):
  from experiments.diagnose import diagnose, find_clips
  from p3sim_jax.simulator.clip_diagnostics import step_pairs

  root = tmp_path / "bench"
  for case, seed in (("nvs", 12), ("joint", 11)):  # joint 11: 3 patches mostly disoccluded at t = 3
    clip = generate_clip(seed, SyntheticConfig(size=SIZE, frames=4, **CASE_OVERRIDES[case]))
    save_clip(clip, str(root / case / "clip_000"))
  assert [c for c, _ in find_clips(str(root))] == ["nvs", "joint"]
  assert step_pairs(4, 0, (3, -1), True) == [
    ("from_source", 0, 3),
    ("adjacent", 0, 1),
    ("adjacent", 1, 2),
    ("adjacent", 2, 3),
  ]
  out = tmp_path / "diag"
  c = _diagnose_config(workdir, str(root), str(out))
  c.batch = 3
  summary = diagnose(c, str(out))
  printed = capsys.readouterr().out
  assert "model NLL" in printed and "copy NLL" in printed and "disoccluded" in printed
  res = json.loads((out / "diagnose.json").read_text())
  assert os.path.getsize(out / "diagnose.png") > 10_000
  assert summary["pairs"] == len(res["items"]) == 8 and res["checkpoint_step"] == 7
  assert set(res["tables"]) == {"all", "from_source", "adjacent", "case:nvs", "case:joint"}
  assert res["pairs_per_group"] == {"all": 8, "from_source": 2, "adjacent": 6, "case:nvs": 4, "case:joint": 4}
  chance = np.log(CODEBOOK)
  for m in ("rgb", "depth"):
    row = res["tables"]["all"][m]["all"]
    assert abs(row["model_nll"] - chance) < 0.25  # a random Psi is near uniform over the V codes
    assert row["chance_nll"] == pytest.approx(chance)
    assert 0 <= row["copy_acc"] <= 1 and 0 <= row["codec_reproduce"] <= 1
    assert 0 <= row["copy_nll"] <= chance + 1e-9
  rgb = res["tables"]["all"]["rgb"]
  assert rgb["covisible"]["tokens"] + rgb["disoccluded"]["tokens"] == rgb["all"]["tokens"] == 8 * 4 * G * G
  assert rgb["all"]["copy_acc"] > rgb["all"]["model_acc"]  # copying beats a random model


def test_rollout_steps_and_evaluation_items_carry_the_teacher_forced_numbers(sim, workdir, tmp_path, monkeypatch):
  import experiments.rollout as rollout_mod
  from experiments.configs import rollout as rollout_config
  from p3sim_jax.eval.items import ItemError
  from p3sim_jax.eval.runner import evaluate
  from p3sim_jax.eval.synthetic import SyntheticBenchmark
  from p3sim_jax.simulator import build
  from p3sim_jax.simulator.predictor import SimulatorPredictor

  P, chance = G * G, np.log(CODEBOOK)
  # The rollout: every step's record holds the table of the prompt it sampled from.
  c = rollout_config.get_config()
  c.clip.case, c.rollout.steps = "joint", 2
  c.pretrain.sequence = _pretrain_config().sequence
  monkeypatch.setattr(build, "build_simulator", lambda config, **kw: (sim, 7))  # the shared, compiled Psi
  summary = rollout_mod.rollout(c, str(tmp_path / "rollout"))
  steps = json.loads((tmp_path / "rollout" / "metrics.json").read_text())["steps"]
  assert [s["layout"]["target"] for s in steps] == [1, 2]  # step 2: the anchored three-slot prompt
  for s in steps:
    row = s["teacher_forced"]["rgb"]["all"]
    assert row["tokens"] == 4 * P and abs(row["model_nll"] - chance) < 0.25 and 0 <= row["copy_acc"] <= 1
    assert s["teacher_forced"]["depth"]["all"]["tokens"] == 2 * s["evidence"]["depth_query"]
  assert summary["tf_rgb_nll"] == [s["teacher_forced"]["rgb"]["all"]["model_nll"] for s in steps]
  assert len(summary["copy_rgb_nll"]) == 2

  # The evaluation predictor: per item, flat metrics (averaged in the aggregate) and the table.
  from data_pipeline.clip_format import load_clip

  root = tmp_path / "bench"
  save_clip(
    generate_clip(11, SyntheticConfig(size=SIZE, frames=4, **CASE_OVERRIDES["joint"])), str(root / "joint" / "c0")
  )
  bench = SyntheticBenchmark(str(root), load_clip, target_frames=(3,))
  predictor = SimulatorPredictor(sim)
  with pytest.raises(ItemError, match="must follow predict"):
    predictor.diagnostics(bench.load(bench.item_names()[0]))
  agg = evaluate(bench, str(tmp_path / "eval"), lambda item, pred: {"psnr": 0.0}, predictor=predictor)
  [rec] = [json.loads(line) for line in (tmp_path / "eval" / "items.jsonl").read_text().splitlines()]
  table = rec["diagnostics"]["teacher_forced"]
  assert rec["diagnostics"]["true_depth"] and table["rgb"]["all"]["tokens"] == 4 * P
  assert table["rgb"]["covisible"]["tokens"] + table["rgb"]["disoccluded"]["tokens"] == 4 * P
  assert rec["metrics"]["tf_rgb_nll"] == pytest.approx(table["rgb"]["all"]["model_nll"])
  assert rec["metrics"]["copy_rgb_disoccluded_nll"] == pytest.approx(table["rgb"]["disoccluded"]["copy_nll"])
  assert agg["tf_rgb_nll"] == pytest.approx(rec["metrics"]["tf_rgb_nll"]) and "tf_depth_acc" in agg


def test_batched_diagnostics_equal_one_item_at_a_time(sim, tmp_path):
  """diagnostics_many (one teacher-forced call for a batch, which the runner makes with
  batch_items > 1) gives each item the numbers diagnostics gives it alone (up to the float
  rounding of the longer padded batch), and the batched evaluation records them."""
  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.items import ItemError
  from p3sim_jax.eval.runner import evaluate
  from p3sim_jax.eval.synthetic import SyntheticBenchmark
  from p3sim_jax.simulator.predictor import SimulatorPredictor

  root = tmp_path / "bench"
  for i, case in enumerate(("joint", "nvs")):
    clip = generate_clip(20 + i, SyntheticConfig(size=SIZE, frames=4, **CASE_OVERRIDES[case]))
    save_clip(clip, str(root / case / f"c{i}"))
  bench = SyntheticBenchmark(str(root), load_clip, target_frames=(3,))
  items = [bench.load(name) for name in bench.item_names()]
  predictor = SimulatorPredictor(sim)
  alone = []
  for item in items:
    predictor.predict(item.request())
    alone.append(predictor.diagnostics(item))
  predictor.predict_many([item.request() for item in items], pad_to=2)
  together = predictor.diagnostics_many(items)
  for a, t in zip(alone, together):
    assert a["detail"]["true_depth"] == t["detail"]["true_depth"]
    assert a["metrics"].keys() == t["metrics"].keys()
    for k in a["metrics"]:
      assert t["metrics"][k] == pytest.approx(a["metrics"][k], rel=1e-4, abs=1e-5), k
  # an item not just predicted fails alone, not its batch
  predictor.predict(items[0].request())
  first, second = predictor.diagnostics_many(items)
  assert isinstance(second, ItemError) and first["metrics"].keys() == alone[0]["metrics"].keys()

  agg = evaluate(bench, str(tmp_path / "eval"), lambda item, pred: {"psnr": 0.0}, predictor=predictor, batch_items=2)
  recs = {r["name"]: r for r in map(json.loads, (tmp_path / "eval" / "items.jsonl").read_text().splitlines())}
  for item, a in zip(items, alone):
    assert recs[item.name]["metrics"]["tf_rgb_nll"] == pytest.approx(a["metrics"]["tf_rgb_nll"], rel=1e-4)
  assert agg["items"] == 2 and "tf_rgb_nll" in agg
