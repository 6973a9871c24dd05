"""The P3Sim simulator: Psi + Gamma + mu + HLQ codecs at rollout time. See docs/interfaces.md
"## Simulator"."""

from p3sim_jax.simulator.config import SimulatorConfig
from p3sim_jax.simulator.frame import Frame, check_frame
from p3sim_jax.simulator.prompt import SlotLayout, StepPrompt, step_prompt
from p3sim_jax.simulator.rollout import Rollout
from p3sim_jax.simulator.simulator import Simulator
from p3sim_jax.simulator.types import Observation, PartialItem, PartialStepResult, PointPrompt, StepItem, StepResult

__all__ = [
  "Simulator",
  "SimulatorConfig",
  "StepResult",
  "StepItem",
  "Observation",
  "PartialItem",
  "PartialStepResult",
  "PointPrompt",
  "Frame",
  "check_frame",
  "Rollout",
  "SlotLayout",
  "StepPrompt",
  "step_prompt",
]
