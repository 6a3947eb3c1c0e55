"""Fixtures of the robot tests: a simulated STS3215 bus on a pty (robot/sim/bus.py)."""

from __future__ import annotations

import pytest

from clon.robot.sim.mujoco_gl import headless_gl_default

headless_gl_default()  # before any test module imports mujoco: its GL backend is fixed at import


@pytest.fixture
def sim():
    """Six simulated STS3215 on a pseudo-terminal, motion 6x faster than real time."""
    from clon.robot.sim.bus import SimBus

    with SimBus(speed=20000.0, time_scale=6.0) as s:
        yield s
