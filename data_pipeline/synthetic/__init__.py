"""The synthetic world: procedural multi-object scenes with exact depth, flow, labels, poses."""

from data_pipeline.synthetic.config import TRAJECTORIES, SyntheticConfig
from data_pipeline.synthetic.generate import generate_clip
from data_pipeline.synthetic.scene import SyntheticScene, sample_scene

__all__ = ["SyntheticConfig", "TRAJECTORIES", "generate_clip", "sample_scene", "SyntheticScene"]
