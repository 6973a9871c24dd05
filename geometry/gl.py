"""The one place that chooses the headless OpenGL backend and imports pyrender.

PyOpenGL reads PYOPENGL_PLATFORM when it is first imported, so the choice must be
made before anything imports pyrender. Default: OSMesa (Mesa llvmpipe; measured
faster here than EGL). Set PYOPENGL_PLATFORM=egl (or `glx` with a display) to
pick another. Everything in this project that renders imports pyrender from here.
"""

import atexit
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import ctypes  # noqa: E402

import OpenGL.contextdata  # noqa: E402  (must follow the environment choice)
import pyrender  # noqa: E402


def _hashable_context_id(get_context):
  """OSMesa context ids are fresh ctypes pointer objects that never compare equal, so
  pyrender's shader cache (keyed by context) misses on every draw and recompiles every
  shader: ~4x slower renders and a leak. Key by the pointer's address instead. EGL and
  GLX already return ints and are unaffected."""

  def get_context_id(context=None):
    ctx = get_context(context)
    return ctx if isinstance(ctx, int) else ctypes.cast(ctx, ctypes.c_void_p).value

  return get_context_id


OpenGL.contextdata.getContext = _hashable_context_id(OpenGL.contextdata.getContext)

BACKEND = os.environ["PYOPENGL_PLATFORM"]

_renderers: dict[tuple[int, int], "pyrender.OffscreenRenderer"] = {}


def offscreen_renderer(width: int, height: int) -> "pyrender.OffscreenRenderer":
  """A process-wide renderer per size: creating a GL context costs ~10-50 ms."""
  key = (int(width), int(height))
  if key not in _renderers:
    _renderers[key] = pyrender.OffscreenRenderer(viewport_width=key[0], viewport_height=key[1])
  return _renderers[key]


class DrawOrderNode(pyrender.Node):
  """A mesh node drawn in the order it was numbered (`index`, 0, 1, ... within one scene).

  pyrender keeps a scene's mesh nodes in a set and draws them in that set's order (a stable
  sort by distance to the camera, which is equal for nodes at one pose). With nodes hashed by
  their address that order changed from run to run, and so did which of two surfaces at the
  same depth passed the depth test. Hashed by a small index, a set iterates in index order,
  so the first item drawn wins a tie, every run."""

  def __init__(self, index: int, **kwargs):
    super().__init__(**kwargs)
    self._draw_index = int(index)

  def __hash__(self) -> int:
    return self._draw_index


@atexit.register
def _release_renderers() -> None:
  # Deleting GL contexts while the interpreter tears down modules prints PyOpenGL
  # import errors; release them while everything is still importable.
  while _renderers:
    try:
      _renderers.popitem()[1].delete()
    except Exception:  # e.g. EGL's display already terminated by its own atexit hook
      pass


__all__ = ["pyrender", "BACKEND", "DrawOrderNode", "offscreen_renderer"]
