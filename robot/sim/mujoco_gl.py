"""MuJoCo with a headless OpenGL backend where there is no display.

MuJoCo fixes its GL backend when it is first imported (``MUJOCO_GL``, read by
``mujoco/rendering/classic/gl_context.py``); its default, GLFW, needs an X display, which a robot-side
computer or CI usually lacks. Every module of the robot stage imports MuJoCo through ``import_mujoco``.
"""

from __future__ import annotations

import ctypes.util
import os
import sys


def headless_gl_default() -> str | None:
    """Set ``MUJOCO_GL`` to egl (or osmesa) when it is unset, MuJoCo is not imported yet and there is no
    display; returns the value in effect. A user's ``MUJOCO_GL`` is never changed."""
    if "MUJOCO_GL" in os.environ or "mujoco" in sys.modules or not sys.platform.startswith("linux"):
        return os.environ.get("MUJOCO_GL")
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    # MuJoCo's egl/osmesa contexts go through PyOpenGL, whose platform must agree (onboarding/render.py sets it)
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if platform in ("egl", "osmesa"):
        backend = platform
    elif ctypes.util.find_library("EGL"):
        backend = "egl"
    elif ctypes.util.find_library("OSMesa"):
        backend = "osmesa"
    else:
        return None
    os.environ["MUJOCO_GL"] = backend
    return backend


def import_mujoco():
    headless_gl_default()
    import mujoco

    return mujoco
