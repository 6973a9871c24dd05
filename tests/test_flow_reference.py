"""Flow tokens relative to a still world (geometry.flow_reference; data.flow_reference and the
simulator's flow_reference): the static flow is the camera's motion alone, the relative flow is
an object's own motion and round-trips; the store holds the relative codes and says so, a
sequence builder refuses a store of the other reference, and the simulator prompts and reads
back the same field."""

import dataclasses

import numpy as np
import pytest
from ml_collections import ConfigDict

from data_pipeline.clip_format import save_clip
from data_pipeline.pair_flow import flow_between, static_flow_between
from data_pipeline.preprocess import preprocess
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.sequence_recipe import SequenceRecipe
from data_pipeline.synthetic import SyntheticConfig, generate_clip
from data_pipeline.token_store import TokenStore
from data_pipeline.training_sequences import SequenceBuilder
from geometry.conditioning import reproject_flow
from geometry.flow_reference import absolute_from_static, relative_to_static, static_flow
from p3sim_jax.sequence import parse
from p3sim_jax.simulator import Simulator, check_frame
from p3sim_jax.simulator.build import check_flow_reference
from p3sim_jax.simulator.partial import PartialDynamics
from p3sim_jax.train import run_config
from tests.fixtures import tiny_sim
from tests.fixtures.data import tiny_config

GAPS = 2
FRAMES = 4


def test_static_flow_is_the_camera_motion_alone():
  # A fronto-parallel plane at depth z, the camera moving right by t: every pixel moves left
  # by f t / z, whatever the labels say.
  f, z, t = 50.0, 2.0, 0.1
  K = np.array([[f, 0, 15.5], [0, f, 15.5], [0, 0, 1]])
  depth = np.full((32, 32), z)
  depth[:3] = 0  # no measurement: no static flow
  target = np.eye(4)
  target[0, 3] = t
  flow, valid = static_flow(depth, K, np.eye(4), target)
  np.testing.assert_array_equal(valid, depth > 0)
  np.testing.assert_allclose(flow[valid][:, 0], -f * t / z, atol=1e-5)
  np.testing.assert_allclose(flow[valid][:, 1], 0.0, atol=1e-5)
  # Gamma's flow of the same depth with every object still in the world.
  seg = np.zeros((32, 32), np.int32)
  seg[10:20, 10:20] = 3
  gamma, gamma_valid = reproject_flow(depth, depth > 0, seg, K, np.eye(4), target, {0: np.eye(4), 3: np.eye(4)})
  np.testing.assert_array_equal(gamma_valid, valid)
  np.testing.assert_allclose(gamma, flow, atol=1e-5)


@pytest.fixture(scope="module")
def collision():
  return generate_clip(4, SyntheticConfig(size=64, frames=3), family="collision")


def test_relative_flow_is_the_objects_own_motion_and_round_trips(collision):
  c = collision
  flow, valid = flow_between(c, 0, 1)
  static, static_valid = static_flow_between(c, 0, 1)
  rel = relative_to_static(flow, valid, static, static_valid)
  still = [k for k, m in c.motions(0, 1).items() if np.allclose(m, np.eye(4), atol=1e-9)]
  moving = [k for k, m in c.motions(0, 1).items() if not np.allclose(m, np.eye(4), atol=1e-4)]
  assert 0 in still and moving  # the background stands, the thrown object moves
  both = valid & static_valid
  on_still = both & np.isin(c.seg[0], still)
  on_moving = both & np.isin(c.seg[0], moving)
  assert on_still.sum() > 100 and on_moving.sum() > 10
  np.testing.assert_allclose(rel[on_still], 0.0, atol=1e-3)  # the camera's share is gone
  assert np.abs(static[on_still]).max() > 0.5  # ... and it was there to take away
  assert np.linalg.norm(rel[on_moving], axis=-1).mean() > 0.05
  back = absolute_from_static(rel[None], static, static_valid)[0]
  np.testing.assert_allclose(back[both], flow[both], atol=1e-4)
  np.testing.assert_array_equal(rel[~valid], 0.0)  # undefined flow stays 0, as image-flow tokens have it


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
  root = tmp_path_factory.mktemp("flow_reference")
  cfg = SyntheticConfig(size=64, frames=FRAMES, min_objects=2, max_objects=3, static_object_prob=0.0, supersample=1)
  clips = [generate_clip(seed, cfg) for seed in (1, 2)]
  for i, c in enumerate(clips):
    save_clip(c, str(root / "clips" / f"clip_{i}"))
  config = tiny_config(str(root / "store"))
  codecs = reference_codecs(config.sequence)
  out = {}
  for reference in ("image", "static"):
    path = str(root / f"store_{reference}")
    preprocess(str(root / "clips"), path, codecs, config.sequence, flow_gaps=GAPS, flow_reference=reference)
    out[reference] = TokenStore(path)
  # Adjacent frames only: the clips' own (visibility-tested) flow, as a real video's store has it.
  path = str(root / "store_static_adjacent")
  preprocess(str(root / "clips"), path, codecs, config.sequence, flow_reference="static")
  out["static_adjacent"] = TokenStore(path)
  return clips, out, codecs, config


def test_the_store_holds_relative_codes_and_says_so(stores):
  clips, out, codecs, _ = stores
  image, static = out["image"], out["static"]
  assert image.flow_reference == "image" and "reference" not in image.modalities["flow"]  # plan as before
  assert static.flow_reference == "static" and static.modalities["flow"]["reference"] == "static"
  for g in (1, 2):
    name = f"flow@{g}" if g > 1 else "flow"
    for i, clip in enumerate(clips):
      got = static.read([(name, i, range(FRAMES - g))])[0]
      rel = []
      for t in range(FRAMES - g):
        f, v = flow_between(clip, t, t + g)
        rel.append(relative_to_static(f, v, *static_flow_between(clip, t, t + g)))
      np.testing.assert_array_equal(got, np.asarray(codecs["flow"].encode(np.stack(rel))))
    # the second clip's camera moves (the first's stands): its image-flow codes differ
    assert not np.array_equal(got, image.read([(name, 1, range(FRAMES - g))])[0])


def test_a_clips_own_flow_is_stored_relative_too(stores):
  clips, out, codecs, _ = stores
  store = out["static_adjacent"]
  assert store.flow_reference == "static" and int(store.flow_gaps.max()) == 1
  for i, clip in enumerate(clips):
    got = store.read([("flow", i, range(FRAMES - 1))])[0]
    rel = [relative_to_static(clip.flow[t], clip.flow_valid[t], *static_flow_between(clip, t, t + 1)) for t in range(3)]
    np.testing.assert_array_equal(got, np.asarray(codecs["flow"].encode(np.stack(rel))))


def test_sequences_refuse_a_store_of_the_other_reference(stores):
  _, out, _, config = stores
  SequenceBuilder(out["image"], SequenceRecipe.from_config(config), seed=0)
  with pytest.raises(ValueError, match="flow_reference"):
    SequenceBuilder(out["static"], SequenceRecipe.from_config(config), seed=0)
  config.data.flow_reference = "static"
  try:
    SequenceBuilder(out["static"], SequenceRecipe.from_config(config), seed=0)
    with pytest.raises(ValueError, match="flow_reference"):
      SequenceBuilder(out["image"], SequenceRecipe.from_config(config), seed=0)
  finally:
    config.data.flow_reference = "image"
  config.data.flow_reference = "sideways"
  try:
    with pytest.raises(ValueError, match="flow_reference must be one of"):
      SequenceRecipe.from_config(config)
  finally:
    config.data.flow_reference = "image"


def test_a_run_refuses_a_store_of_the_other_reference_before_writing(stores, tmp_path):
  from data_pipeline.psi_data import make_heldout, make_source
  from p3sim_jax import parallel

  _, out, _, config = stores
  mesh = parallel.make_mesh(ConfigDict(dict(data=-1, fsdp=1, tensor=1)))
  c = config.copy_and_resolve_references()
  c.data.source, c.data.store, c.data.flow_reference = "pipeline", str(out["image"].path), "static"
  with pytest.raises(ValueError, match="holds flow relative to 'image'"):
    make_source(c, mesh)  # data_pipeline.psi_data checks before experiments.pretrain's train() writes
  c.data.store = str(out["static"].path)
  c.heldout = ConfigDict(dict(store=str(out["image"].path), every=1, batches=1, seed=1))
  with pytest.raises(ValueError, match="holds flow relative to 'image'"):
    make_heldout(c, mesh, None)
  assert not list(tmp_path.iterdir())


def test_the_simulator_takes_the_runs_reference(tmp_path):
  assert check_flow_reference(str(tmp_path / "none"), "") == "image"  # no config.json: image flow
  run = tmp_path / "run"
  run_config.save(str(run), ConfigDict(dict(model=dict(d_model=8), data=dict(flow_reference="static"))))
  assert check_flow_reference(str(run), "") == "static"
  assert check_flow_reference(str(run), "static") == "static"
  with pytest.raises(ValueError, match="trained with data.flow_reference='static'"):
    check_flow_reference(str(run), "image")


@pytest.fixture(scope="module")
def static_pd():
  base = tiny_sim.tiny_simulator()  # the shared sampler (one compile for the session)
  config = dataclasses.replace(base.config, flow_reference="static")
  return PartialDynamics(Simulator(base.sampler, base.vocab, base.codecs, config))


def test_partial_dynamics_prompts_and_reads_back_relative_flow(static_pd, collision):
  pd, c = static_pd, collision
  src = check_frame(c.rgb[0], c.depth[0], c.K, c.poses[0], c.seg[0])
  known = {0: np.eye(4), 1: c.motions(0, 1)[1]}
  out = pd.step(src, c.poses[1], known, key=5)
  vocab, sim = pd.sim.vocab, pd.sim
  static, static_valid = static_flow(src.depth, src.K, src.pose, c.poses[1])
  # The evidence is the codes of Gamma's flow minus the static flow ...
  cond = out.conditioning
  want = sim.encode("flow", relative_to_static(cond.flow, cond.flow_valid, static, static_valid)[None])[0]
  ev = parse(vocab, out.prompt.prompt.evidence.tokens)
  present = ev.present[("flow", 1)]
  assert present.any()
  np.testing.assert_array_equal(ev.codes[("flow", 1)][present], want[present])
  # ... the sampled flow is the decoded codes plus the static flow, the given flow exact.
  decoded = sim.decode("flow", out.samples.code_grid(vocab, "flow", 1))
  free = ~out.flow_known
  np.testing.assert_allclose(out.flow[:, free], absolute_from_static(decoded, static, static_valid)[:, free], atol=1e-5)
  np.testing.assert_array_equal(out.flow[0][out.flow_known], cond.flow[out.flow_known])
