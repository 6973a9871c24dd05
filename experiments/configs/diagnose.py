"""Teacher-forced diagnostics of Psi on held-out step prompts (experiments/diagnose.py).

    python -m experiments.diagnose --config experiments/configs/diagnose.py --config.workdir=runs/tiny \
        --config.clips=runs/eval/synthetic_data [--config.codecs.rgb=runs/hlq_rgb/codec ...]

`pretrain` is used only when the workdir holds no config.json (a pretraining run writes one):
with `pretrain_from_workdir` the run's own config rebuilds Psi, whatever its size.
"""

from ml_collections import ConfigDict

from experiments.configs import rollout as rollout_config
from experiments.configs import tiny


def get_config() -> ConfigDict:
  c = ConfigDict()
  c.workdir = "runs/tiny"  # pretraining workdir (WORKDIR/checkpoints/STEP, WORKDIR/config.json)
  c.step = 0  # checkpoint step; 0 = latest
  c.pretrain_from_workdir = True  # the model/sequence config from WORKDIR/config.json when present
  c.pretrain = tiny.get_config()  # otherwise this one (must match the run)
  # Per modality: a codec directory (experiments.train_tokenizer's WORKDIR/codec), "reference"
  # (data_pipeline's training-free codec) or "none" -- the codecs that built the run's store.
  c.codecs = ConfigDict(dict(rgb="reference", depth="reference", flow="reference"))
  c.simulator = rollout_config.simulator_config()  # the prompt layout switches (use_flow, ...)
  # Held-out clips: one clip directory, a directory of clips, or the synthetic benchmark's
  # ROOT/<case>/<clip> (experiments.evaluate --benchmark synthetic writes one).
  c.clips = ""
  c.cases = ""  # benchmark layout: comma-separated cases to keep ("" = all)
  c.max_clips = 0  # per case (0 = all)
  # Step pairs per clip: (source, t) for t in targets (negative counts from the end, as
  # the benchmark's target_frames), plus every adjacent pair (t, t + 1) when `adjacent`.
  c.pairs = ConfigDict(dict(source=0, targets=(3, -1), adjacent=True))
  c.batch = 8  # step prompts per forward pass
  c.sampler_mesh = rollout_config.sampler_mesh()  # rows split over data x fsdp
  c.seed = 0  # patch orders: key = f(seed, pair name), as the evaluation predictor
  c.out = ""  # default: WORKDIR/diagnose
  return c
