"""SO-101 kinematics: FK against MuJoCo's independent model, IK property test, unreachable targets."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clon.robot.kinematics import APPROACH_AXIS, DOWN, URDF_LOWER, URDF_UPPER, UnreachableError, fk, solve_ik

mujoco = pytest.importorskip("mujoco", reason="the 'sim' extra (mujoco) is not installed")


@pytest.fixture(scope="module")
def arm():
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.sim.arm import SimArm

    return SimArm(default_calibration())


def test_fk_matches_the_mujoco_mjcf(arm):
    """The so101_new_calib.urdf numbers and the wheel's MJCF are two sources: they must agree."""
    rng = np.random.default_rng(0)
    names = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
    for _ in range(25):
        q = rng.uniform(URDF_LOWER, URDF_UPPER)
        arm.set_joints_deg(dict(zip(names, np.degrees(q))))
        assert np.linalg.norm(arm.gripper_frame_position() - fk(q)[:3, 3]) < 1e-5


def test_zero_pose_is_the_stretched_arm():
    t = fk(np.zeros(5))
    assert t[0, 3] == pytest.approx(0.391, abs=2e-3) and t[2, 3] == pytest.approx(0.2265, abs=2e-3)
    assert t[:3, APPROACH_AXIS] == pytest.approx([1.0, 0.0, 0.0], abs=0.05)  # jaws point forward


# Top-down reachable region on the table in front of the base (mapped once over a grid: r 0.10-0.30 m
# at z <= 0.05 m; wrist_flex's 95 deg limit caps top-down grasps at about 8 cm height).
@settings(max_examples=40, deadline=None)
@given(
    r=st.floats(0.12, 0.28),
    azimuth=st.floats(-1.2, 1.2),
    z=st.floats(0.0, 0.05),
    yaw=st.floats(-1.0, 1.0),
)
def test_fk_of_ik_is_within_1mm_and_in_limits(r, azimuth, z, yaw):
    p = np.array([r * math.cos(azimuth), r * math.sin(azimuth), z])
    res = solve_ik(p, DOWN, roll=yaw)
    t = fk(res.q)
    assert np.linalg.norm(t[:3, 3] - p) < 1e-3
    assert np.all(res.q >= URDF_LOWER - 1e-12) and np.all(res.q <= URDF_UPPER + 1e-12)
    assert math.degrees(math.acos(np.clip(t[:3, APPROACH_AXIS] @ DOWN, -1, 1))) <= 3.0


def test_calibration_limits_are_respected():
    lo, hi = URDF_LOWER.copy(), URDF_UPPER.copy()
    hi[3] = math.radians(70.0)  # a wrist that cannot flex as far
    p = (0.30, 0.0, 0.0)
    with pytest.raises(UnreachableError):
        solve_ik(p, lower=lo, upper=hi)
    assert solve_ik(p).q[3] > math.radians(70.0)  # it needed more than 70 deg


@pytest.mark.parametrize("p", [(0.60, 0.0, 0.0), (0.05, 0.0, 0.0), (0.20, 0.0, 0.30), (-0.25, 0.0, 0.0)])
def test_unreachable_targets_raise_never_clip(p):
    with pytest.raises(UnreachableError, match="not reachable.*misses by"):
        solve_ik(p)


@pytest.mark.parametrize("turn", [1, -1])
def test_a_level_jaw_pose_exists_where_level_jaw_axes_says(turn):
    """The tilted approach in the arm's plane, with the roll at the level side, is reached strictly (3 deg) with
    the gripper frame's x axis level along the predicted heading; the wrong side's heading is not."""
    from clon.robot.kinematics import level_jaw_approach, level_jaw_axes

    point, offset = np.array([0.20, 0.08, 0.10]), np.array([-0.0254, 0.0, -0.0009])
    heading, outward = level_jaw_axes(point, offset[0], turn)
    assert abs(heading @ outward) < 1e-12 and outward @ point[:2] > 0
    approach = level_jaw_approach(point, offset[0], turn, 20.0)
    assert math.degrees(math.acos(-approach[2])) == pytest.approx(20.0)
    res = solve_ik(point, approach, math.radians(-90.0 * turn), tool_offset=offset)  # turn +1: the level side is roll -90 deg
    x = fk(res.q)[:3, 0]
    assert abs(x[2]) < 0.06 and x[:2] @ heading > 0.995  # level, along the heading (within ~5 deg)
    other = level_jaw_axes(point, offset[0], -turn)[0]
    assert x[:2] @ other < 0.9  # the other side's heading is a different pose
    with pytest.raises(UnreachableError, match="level-jaw"):
        level_jaw_axes([0.045, 0.0, 0.1], offset[0], turn)  # on the pan axis: no plane through it fits
