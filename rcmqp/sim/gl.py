"""Which OpenGL backend MuJoCo renders with: ``MUJOCO_GL`` (``glfw`` on a desktop, ``osmesa`` or
``egl`` headless), read once when MuJoCo is first imported. This module imports no MuJoCo, so it
can set the variable in time. On Debian, ``libosmesa6`` provides OSMesa and ``libegl1`` EGL.
"""

from __future__ import annotations

import ctypes.util
import os


def default_gl_backend() -> str | None:
    """Set ``MUJOCO_GL`` for offscreen rendering where nothing chose it and no display exists:
    ``osmesa`` if libOSMesa is installed (software, needs no device), else ``egl``. Returns the
    backend in force (None: MuJoCo's default, GLFW on a desktop). Has effect only before MuJoCo's
    rendering module is first imported."""
    if os.environ.get("MUJOCO_GL"):
        return os.environ["MUJOCO_GL"]
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    for backend, library in (("osmesa", "OSMesa"), ("egl", "EGL")):
        if ctypes.util.find_library(library):
            os.environ["MUJOCO_GL"] = backend
            return backend
    return None


NO_GL_HINT = (
    "offscreen rendering needs an OpenGL context: on a headless Linux machine install OSMesa "
    "(Debian: apt-get install libosmesa6) or EGL (libegl1) and set MUJOCO_GL=osmesa or MUJOCO_GL=egl "
    "before starting Python (the rcmqp command does this itself when no display exists)"
)
