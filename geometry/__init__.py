"""Geometry (NumPy only): the geometrizer Gamma and the persistent scene memory mu.

from geometry import geometrize, SceneMemory
"""

from geometry.conditioning import Conditioning
from geometry.geometrizer import GeometrizerConfig, geometrize
from geometry.memory import MemoryConfig, MemorySnapshot, SceneMemory
from geometry.rgb_evidence import EvidenceRule, RgbEvidence, rgb_evidence

__all__ = [
  "Conditioning",
  "EvidenceRule",
  "GeometrizerConfig",
  "geometrize",
  "MemoryConfig",
  "MemorySnapshot",
  "RgbEvidence",
  "rgb_evidence",
  "SceneMemory",
]
