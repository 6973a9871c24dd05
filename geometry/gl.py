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


@atexit.register
def _release_renderers() -> None:
  # Deleting GL contexts while the interpreter tears down modules prints PyOpenGL
  # import errors; release them while everything is still importable.
  while _renderers:
    try:
      _renderers.popitem()[1].delete()
    except Exception:  # e.g. EGL's display already terminated by its own atexit hook
      pass


__all__ = ["pyrender", "BACKEND", "offscreen_renderer"]
