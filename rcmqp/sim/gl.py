"""Which OpenGL backend MuJoCo renders with (``MUJOCO_GL``, read when MuJoCo is first imported: this module
imports no MuJoCo, so it can set it in time)."""

from __future__ import annotations

import ctypes.util
import os


def default_gl_backend() -> str | None:
    """Where nothing chose it and no display exists, set ``MUJOCO_GL`` to ``osmesa`` if libOSMesa is installed,
    else ``egl``; returns the backend in force (None: MuJoCo's default, GLFW)."""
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
