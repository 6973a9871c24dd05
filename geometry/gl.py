"""The one place that chooses the headless OpenGL backend and imports pyrender.

PyOpenGL reads PYOPENGL_PLATFORM when it is first imported, so the choice must be
made before anything imports pyrender. Default: OSMesa (Mesa llvmpipe; measured
faster here than EGL). Set PYOPENGL_PLATFORM=egl (or `glx` with a display) to
pick another. Everything in this project that renders imports pyrender from here.
"""
import atexit
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import pyrender  # noqa: E402  (must follow the environment choice)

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
        _renderers.popitem()[1].delete()


__all__ = ["pyrender", "BACKEND", "offscreen_renderer"]
