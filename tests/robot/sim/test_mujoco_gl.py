"""MuJoCo's GL backend defaults to a headless one where there is no display, and a user's choice stands."""

import os
import sys

import pytest

from clon.robot.sim.mujoco_gl import headless_gl_default


@pytest.fixture
def no_gl_env(monkeypatch):
    for name in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY", "PYOPENGL_PLATFORM"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delitem(sys.modules, "mujoco", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    return monkeypatch


def test_without_a_display_egl_is_chosen_where_libegl_exists(no_gl_env):
    no_gl_env.setattr("ctypes.util.find_library", lambda name: "libEGL.so.1" if name == "EGL" else None)
    assert headless_gl_default() == "egl"
    assert os.environ["MUJOCO_GL"] == "egl"


def test_osmesa_when_only_osmesa_is_there_or_pyopengl_asks_for_it(no_gl_env):
    no_gl_env.setattr("ctypes.util.find_library", lambda name: "libOSMesa.so.8" if name == "OSMesa" else None)
    assert headless_gl_default() == "osmesa"
    no_gl_env.delenv("MUJOCO_GL")
    no_gl_env.setenv("PYOPENGL_PLATFORM", "osmesa")
    no_gl_env.setattr("ctypes.util.find_library", lambda name: "lib.so")
    assert headless_gl_default() == "osmesa" == os.environ["MUJOCO_GL"]


def test_a_display_or_a_user_choice_is_left_alone(no_gl_env):
    no_gl_env.setenv("DISPLAY", ":0")
    assert headless_gl_default() is None and "MUJOCO_GL" not in os.environ
    no_gl_env.setenv("MUJOCO_GL", "glfw")
    assert headless_gl_default() == "glfw"
