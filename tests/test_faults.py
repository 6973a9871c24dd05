"""Fault injection: the probes of a hostile user, each of which once lost data or failed silently.

Damaged token stores, damaged checkpoints, two runs on one workdir, NaN steps, keep=0, Ctrl-C,
malformed meta.json / index.json. The random-kill loop (SIGKILL/SIGTERM/SIGINT at random
moments, bit-exact against an uninterrupted run) is the slower `python -m experiments.bench.faults`.
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from data_pipeline.preprocess import BadClipError, preprocess
from data_pipeline.psi_data import make_source
from data_pipeline.random_clips import write_random_clips
from data_pipeline.reference_codec import reference_codecs
from data_pipeline.token_store import StoreError, TokenStore
from p3sim_jax import parallel
from p3sim_jax.train.loop import NonFiniteError, train
from p3sim_jax.train.workdir_lock import WorkdirLock, WorkdirLockedError
from tests.fixtures.data import tiny_config
from tests.fixtures.psi import micro_config

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

# ---------------------------------------------------------------- token store


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
  d = tmp_path_factory.mktemp("clips")
  write_random_clips(str(d), 3)
  return str(d)


@pytest.fixture(scope="module")
def cfg():
  return tiny_config()


def _all_codes(store: TokenStore) -> list[np.ndarray]:
  reqs = [(m, i, range(int(store.frames[i]) - (m == "flow"))) for i in range(len(store)) for m in store.modalities]
  return store.read(reqs)


def _shard(out: str, modality: str, row: int) -> str:
  return os.path.join(out, "codes", modality, "c", str(row), "0", "0", "0", "0")


def test_deleted_shard_is_an_error_naming_the_clip_and_preprocess_rewrites_it(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  codecs = reference_codecs(cfg.sequence)
  preprocess(clips, out, codecs, cfg.sequence)
  want = _all_codes(TokenStore(out))
  os.remove(_shard(out, "rgb", 1))
  with pytest.raises(StoreError, match=r"clip 'clip_001'.*rgb.*--verify"):
    _all_codes(TokenStore(out))
  # a plain rerun notices the missing shard (no --verify needed) and rewrites that clip only
  s = preprocess(clips, out, codecs, cfg.sequence)
  assert s.repaired == ["clip_001"] and s.written == 1 and s.skipped_complete == 2 and s.index_written
  for a, b in zip(want, _all_codes(TokenStore(out))):
    np.testing.assert_array_equal(a, b)


def test_flipped_byte_fails_the_checksum_and_verify_rewrites_the_clip(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  codecs = reference_codecs(cfg.sequence)
  preprocess(clips, out, codecs, cfg.sequence)
  want = _all_codes(TokenStore(out))
  path = _shard(out, "depth", 2)
  data = bytearray(open(path, "rb").read())
  data[3] ^= 0x10  # inside frame 0's chunk (the shard index is at the end of the file)
  open(path, "wb").write(bytes(data))
  with pytest.raises(StoreError, match=r"clip 'clip_002'.*depth.*(DATA_LOSS|[Dd]igest)"):
    _all_codes(TokenStore(out))
  assert preprocess(clips, out, codecs, cfg.sequence).repaired == []  # the file is there: only --verify reads it
  s = preprocess(clips, out, codecs, cfg.sequence, verify=True)
  assert s.verified == 3 and s.repaired == ["clip_002"] and s.written == 1
  for a, b in zip(want, _all_codes(TokenStore(out))):
    np.testing.assert_array_equal(a, b)
  assert preprocess(clips, out, codecs, cfg.sequence, verify=True).repaired == []


def _index_variants(index: dict) -> dict[str, object]:
  no_clips = {k: v for k, v in index.items() if k != "clips"}
  short_rows = dict(index, clips=dict(index["clips"], row=index["clips"]["row"][:-1]))
  far_row = dict(index, clips=dict(index["clips"], row=[0, 1, 99]))
  return {
    "not JSON": b"{not json",
    "a list": [index],
    "no clips table": no_clips,
    "lists of unequal length": short_rows,
    "a row outside clip_names": far_row,
    "modalities not a dict": dict(index, modalities=["rgb"]),
    "grid a string": dict(index, grid="4"),
  }


def test_malformed_index_json_gives_a_store_error(clips, cfg, tmp_path):
  out = str(tmp_path / "store")
  preprocess(clips, out, reference_codecs(cfg.sequence), cfg.sequence)
  path = os.path.join(out, "index.json")
  good = json.load(open(path))
  for what, variant in _index_variants(good).items():
    with open(path, "wb") as f:
      f.write(variant if isinstance(variant, bytes) else json.dumps(variant).encode())
    with pytest.raises(StoreError, match="index.json (is damaged|is not a p3sim-token-store|is not valid JSON)"):
      TokenStore(out)
    print("rejected index.json that is", what)


def _meta_variants() -> dict[str, object]:
  return {
    "a list": [{"frames": 5}],
    "unparsable": b"{frames: 5",
    "without frames": {"format": "p3sim-clip", "version": 1},
    "claiming 99 frames": None,  # filled in from the real meta below
    "missing": "delete",
  }


def test_malformed_meta_json_is_a_named_bad_clip_even_with_skip_bad(cfg, tmp_path):
  codecs = reference_codecs(cfg.sequence)
  for i, (what, variant) in enumerate(_meta_variants().items()):
    root = tmp_path / f"clips{i}"
    write_random_clips(str(root), 3)  # 5, 6 and 7 frames
    meta = root / "clip_002" / "meta.json"
    if variant == "delete":
      meta.unlink()
    elif variant is None:
      m = json.load(open(meta))
      meta.write_text(json.dumps(dict(m, frames=99)))
    else:
      meta.write_bytes(variant if isinstance(variant, bytes) else json.dumps(variant).encode())
    with pytest.raises(BadClipError, match="clip_002"):
      preprocess(str(root), str(tmp_path / f"strict{i}"), codecs, cfg.sequence)
    s = preprocess(str(root), str(tmp_path / f"lenient{i}"), codecs, cfg.sequence, skip_bad=True)
    assert s.bad == ["clip_002"] and s.written == 2 and s.index_written, what
    store = TokenStore(str(tmp_path / f"lenient{i}"))
    # the bad clip's claim does not size the store: the longest good clip does
    assert store.names == ["clip_000", "clip_001"] and store.index["max_frames"] == 6, what
    assert store.index["bad_clips"] == ["clip_002"], what


# ---------------------------------------------------------------- training runs


def _run(config, workdir, source=None):
  mesh = parallel.make_mesh(config.mesh)
  return train(config, str(workdir), source or make_source(config, mesh), mesh=mesh)


def _rows(workdir):
  return {r["step"]: r for r in map(json.loads, open(os.path.join(workdir, "metrics.jsonl")))}


def _steps(workdir):
  return sorted(int(d) for d in os.listdir(os.path.join(workdir, "checkpoints")) if d.isdigit())


def _resume_config():
  """The config the fallback and Ctrl-C tests share (one compile)."""
  c = micro_config()
  c.checkpoint.update(every=3, keep=2)
  return c


def test_keep_zero_keeps_every_checkpoint_and_negative_keep_is_rejected(tmp_path):
  c = _resume_config()
  c.checkpoint.update(every=2, keep=0)
  assert _run(c, tmp_path / "run")["step"] == 6
  assert _steps(tmp_path / "run") == [2, 4, 6]
  c.checkpoint.keep = -1
  with pytest.raises(ValueError, match="checkpoint.keep"):
    _run(c, tmp_path / "other")
  c.checkpoint.keep, c.train.steps = 2, 0
  with pytest.raises(ValueError, match="train.steps"):
    _run(c, tmp_path / "other")


class _NanAt:
  """Wraps a source; batch `at` gets NaN loss weights (as a corrupt batch or an overflow would)."""

  def __init__(self, source, at):
    self.source, self.at = source, at

  def __getattr__(self, name):
    return getattr(self.source, name)

  def next_batch(self, seq_len):
    i, batch = self.source.next_index, self.source.next_batch(seq_len)
    if i == self.at:
      batch = dict(batch, loss_weights=batch["loss_weights"] * np.float32(np.nan))
    return batch


def test_nan_step_stops_without_saving_the_poisoned_state(tmp_path):
  c = _resume_config()
  c.checkpoint.update(every=2, keep=0)
  mesh = parallel.make_mesh(c.mesh)
  with pytest.raises(NonFiniteError, match="step 3 .*loss=nan.*newest checkpoint is step 2"):
    _run(c, tmp_path / "run", _NanAt(make_source(c, mesh), at=2))
  assert _steps(tmp_path / "run") == [2]  # step 4 (due) was never saved: it came from step 3's NaN state
  c.schedule.peak_lr = float("nan")  # the probe: rejected before anything runs
  with pytest.raises(ValueError, match="schedule.peak_lr"):
    _run(c, tmp_path / "nan")
  assert not (tmp_path / "nan").exists()


def test_corrupted_latest_checkpoint_falls_back_to_the_previous_one(tmp_path):
  c = _resume_config()
  full, part = tmp_path / "full", tmp_path / "part"
  _run(c, full)
  _run(c, part)
  assert _steps(part) == [3, 6]
  # Every OCDBT data file of step 6, wherever orbax put it: the per-process database and the
  # merged top-level one (values may be inlined in either, depending on the merge's timing).
  data = [f for f in (part / "checkpoints" / "6" / "state").rglob("*") if f.is_file() and f.parent.name == "d"]
  assert data
  for f in data:
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
  c.train.steps = 7
  out = _run(c, part)  # resumes from 3: steps 4-7, bit-exact with the uninterrupted run
  assert out["step"] == 7
  c.train.steps = 6
  a, b = _rows(full), _rows(part)
  for s in (4, 5, 6):
    assert a[s]["loss"] == b[s]["loss"] and a[s]["param_norm"] == b[s]["param_norm"], s
  assert _steps(part) == [6, 7]  # step 6 rewritten, not skipped as present
  moved = os.listdir(part / "checkpoints.unreadable")
  assert len(moved) == 1 and moved[0].startswith("6-")


class _SlowSource:
  """Draws batches slowly, so that signals sent at random times land at many points of a run."""

  def __init__(self, source, delay):
    self.source, self.delay = source, delay

  def __getattr__(self, name):
    return getattr(self.source, name)

  def next_batch(self, seq_len):
    time.sleep(self.delay)
    return self.source.next_batch(seq_len)


def test_sigint_at_many_points_saves_and_returns(tmp_path):
  c = _resume_config()
  mesh = parallel.make_mesh(c.mesh)
  c.train.steps = 1
  _run(c, tmp_path / "warm")  # compiled (shared with the tests above): the timings below are the exit's own
  c.train.steps = 40
  late, sent = [], []
  previous = signal.signal(signal.SIGINT, lambda *a: late.append(a))  # a signal after train() returned

  def interrupt():
    sent.append(time.time())
    os.kill(os.getpid(), signal.SIGINT)

  try:
    rng = np.random.default_rng(0)
    for trial, delay in enumerate(rng.uniform(0.05, 0.5, size=4)):
      workdir = tmp_path / f"run{trial}"
      sent.clear()
      timer = threading.Timer(delay, interrupt)
      timer.start()
      out = _run(c, workdir, _SlowSource(make_source(c, mesh), 0.02))
      timer.join()
      assert out["preempted"] and time.time() - sent[0] < 10, (trial, delay, out)
      assert _steps(workdir)[-1] == out["step"] == max(_rows(workdir)), (trial, delay)
  finally:
    signal.signal(signal.SIGINT, previous)
  assert not late


def test_sigint_during_start_up_is_kept_for_the_loop_not_lost(tmp_path):
  """preemption.defer_signals: a start-up Ctrl-C is recorded (not raised, where JAX's gc callback
  could swallow it), the PreemptionWatch adopts it, and train() returns before compiling."""
  from p3sim_jax.train import preemption

  previous = {s: signal.getsignal(s) for s in preemption.SIGNALS}
  try:
    preemption.defer_signals()
    os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt: only recorded
    assert preemption._pending == ["SIGINT"]
    out = _run(_resume_config(), tmp_path / "run")
    assert out["preempted"] and out["step"] is None
    assert not (tmp_path / "run" / "checkpoints").exists() and not (tmp_path / "run" / "metrics.jsonl").exists()
    assert preemption._pending == [] and signal.getsignal(signal.SIGINT) is previous[signal.SIGINT]
  finally:
    for sig, handler in previous.items():
      signal.signal(sig, handler)
    preemption._pending.clear()


def test_pretraining_configs_load_without_importing_jax():
  """cli.run defers signals before JAX is imported, but the --config file is loaded while the
  flags are defined, earlier: a config that imports JAX reopens the window (base.py did, for
  the axis rules; they live in the JAX-free p3sim_jax/parallel/rules.py now)."""
  code = (
    "import sys\n"
    "from experiments.configs import tiny, small, world_cpu, quickstart, p3sim_7b_v5e256\n"
    "for m in (tiny, small, quickstart, p3sim_7b_v5e256): m.get_config()\n"
    "world_cpu.get_config('s')\n"
    "print('jax' in sys.modules)\n"
  )
  r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.getcwd())
  assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr[-2000:]


EXEC_WINDOW = r"""
import os, signal, sys
from p3sim_jax.train import preemption

preemption.defer_signals()
if os.environ.get("REEXECUTED"):
  print("recorded after the exec:", preemption._pending, flush=True)
  sys.exit(0)
with preemption.held_across_exec():
  os.kill(os.getpid(), signal.SIGINT)  # arrives while the process replaces itself
  os.execve(sys.executable, [sys.executable, "-c", sys.argv[1], sys.argv[1]], dict(os.environ, REEXECUTED="1"))
"""


def test_a_signal_that_arrives_while_the_process_re_executes_itself_is_not_lost():
  """cli.run's set-up may os.execve (process_setup): a signal recorded in memory just before it
  was lost with the old image, and the run trained to the end. Held across the exec, it stays
  pending and the new process records it."""
  r = subprocess.run(
    [sys.executable, "-c", EXEC_WINDOW, EXEC_WINDOW], capture_output=True, text=True, cwd=os.getcwd(), timeout=120
  )
  assert r.returncode == 0 and "recorded after the exec: ['SIGINT']" in r.stdout, (r.returncode, r.stdout, r.stderr)


def test_a_signal_before_the_exec_ends_the_process_by_its_default_action():
  code = (
    "import os, signal\n"
    "from p3sim_jax.train import preemption\n"
    "preemption.defer_signals()\n"
    "os.kill(os.getpid(), signal.SIGTERM)\n"
    "with preemption.held_across_exec():\n"
    "  print('not reached', flush=True)\n"
  )
  r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=os.getcwd(), timeout=120)
  assert r.returncode == -signal.SIGTERM and "not reached" not in r.stdout, (r.returncode, r.stdout, r.stderr)


def test_sigint_in_the_first_second_of_pretrain_is_not_ignored(tmp_path):
  """The bug this guards: a Ctrl-C while JAX was importing was discarded and the run trained to
  the end. Now it exits (during set-up, by the signal; later, before training) within seconds."""
  argv = [
    sys.executable,
    "-m",
    "experiments.pretrain",
    f"--workdir={tmp_path / 'run'}",
    "--config.data.source=synthetic_tokens",
    "--config.train.steps=3",
  ]
  proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=os.getcwd())
  time.sleep(0.5)
  proc.send_signal(signal.SIGINT)
  out, _ = proc.communicate(timeout=120)
  assert '"preempted": false' not in out, out[-2000:]  # it did not run to the end
  assert proc.returncode in (0, 1, 130, -signal.SIGINT), (proc.returncode, out[-2000:])
  assert not (tmp_path / "run" / "checkpoints").exists()


def test_second_run_on_a_locked_workdir_exits_at_once(tmp_path):
  workdir = tmp_path / "run"
  with WorkdirLock(str(workdir)):
    with pytest.raises(WorkdirLockedError, match=f"pid {os.getpid()}|in use"):
      _run(micro_config(), workdir)
  assert not (workdir / "metrics.jsonl").exists() and not (workdir / "checkpoints").exists()


def test_workdir_lock_is_released_by_kill_9(tmp_path):
  code = (
    "import sys, time; from p3sim_jax.train.workdir_lock import WorkdirLock; "
    f"lock = WorkdirLock({str(tmp_path)!r}).acquire(); print('locked', flush=True); time.sleep(60)"
  )
  proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=os.getcwd())
  try:
    assert proc.stdout.readline().strip() == "locked"
    with pytest.raises(WorkdirLockedError, match=f"pid {proc.pid} on host"):
      WorkdirLock(str(tmp_path)).acquire()
  finally:
    proc.kill()
    proc.wait()
  WorkdirLock(str(tmp_path)).acquire().release()  # no stale lock after kill -9


# ---------------------------------------------------------------- entry points and processes


@pytest.mark.parametrize(
  "argv, match",
  [
    (["experiments.make_synthetic", "--clips=-3"], "--clips must be a positive integer"),
    (
      ["experiments.evaluate", "--benchmark=seva", "--data=.", "--predictions=/no/such/dir"],
      "is not a directory",
    ),
  ],
)
def test_entry_points_reject_runs_that_would_do_nothing(tmp_path, argv, match):
  argv = argv + ([f"--out={tmp_path / 'out'}"])
  env = dict(os.environ, P3SIM_CPU_RUNTIME="0")
  r = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, cwd=os.getcwd(), env=env)
  assert r.returncode != 0 and match in r.stderr, r.stderr[-2000:]
  assert not (tmp_path / "out").exists()


_LOADER_CHILD = """
import os, sys, time
os.environ["JAX_PLATFORMS"] = "cpu"
import jax
from jax.sharding import NamedSharding, PartitionSpec
from data_pipeline.loader import make_train_loader
from tests.fixtures.data import build_tiny_store, tiny_config

def main():
  root = sys.argv[1]
  build_tiny_store(root + "/clips", root + "/store", n=3)
  cfg = tiny_config(root + "/store")
  cfg.data.worker_count = 1
  mesh = jax.make_mesh((1,), ("data",), devices=jax.devices()[:1])
  loader = make_train_loader(cfg, mesh, NamedSharding(mesh, PartitionSpec("data")))
  loader.next_local()
  print("ready", flush=True)
  time.sleep(120)

if __name__ == "__main__":
  main()
"""


def test_kill_9_of_the_trainer_takes_its_grain_workers_with_it(tmp_path):
  script = tmp_path / "child.py"
  script.write_text(_LOADER_CHILD)
  env = dict(os.environ, PYTHONPATH=os.getcwd())
  proc = subprocess.Popen(
    [sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env, start_new_session=True
  )

  def group():
    out = subprocess.run(["ps", "-o", "pid=", "-g", str(proc.pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split() if int(p) != proc.pid]

  try:
    assert proc.stdout.readline().strip() == "ready"
    assert group(), "expected a grain worker (and multiprocessing's resource tracker)"
    proc.kill()
    proc.wait()
    deadline = time.time() + 20
    while group() and time.time() < deadline:
      time.sleep(0.2)
    left = group()
    assert not left, f"processes outlived kill -9 of their trainer: {left}"
  finally:
    for pid in group():
      os.kill(pid, signal.SIGKILL)
