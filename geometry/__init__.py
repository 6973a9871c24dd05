"""Geometry (NumPy only): the geometrizer Gamma and the persistent scene memory mu.

from geometry import geometrize, SceneMemory
"""

from geometry.conditioning import Conditioning
from geometry.geometrizer import GeometrizerConfig, geometrize
from geometry.memory import MemoryConfig, MemorySnapshot, SceneMemory

__all__ = ["Conditioning", "GeometrizerConfig", "geometrize", "MemoryConfig", "MemorySnapshot", "SceneMemory"]
