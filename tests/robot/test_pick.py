"""Pick-and-place over the simulated bus: in-limit goals only, step caps, faults -> torque off + named error."""

import math

import numpy as np
import pytest

from clon.robot.feetech.bus import FeetechBus
from clon.robot.feetech.errors import ChecksumError, MotorNotRespondingError, MotorOverloadError
from clon.robot.motor_calibration import JointLimitError, default_calibration, write_to_bus
from clon.robot.kinematics import UnreachableError
from clon.robot.pick import (
    MotionError,
    NoDetectionError,
    PickConfig,
    StepCapError,
    box_centre_pixel,
    execute,
    goals_for,
    gripper_position,
    interpolate,
    joints_from_bus,
    locate_target,
    plan_pick,
)
from clon.robot.sim.bus import SimBus
from clon.robot.sim.scene import SIM_BASE, ColourStandInDetector, render_scene
from clon.robot.so101 import ARM_JOINTS, SO101_MOTORS
from clon.robot.table_calibration import DEFAULT_LAYOUT, calibrate_table

CAL = default_calibration()
FAST = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0, approach_height=0.03)


@pytest.fixture(scope="module")
def plan():
    return plan_pick((0.22, 0.17), (0.30, 0.10), SIM_BASE, CAL, FAST)


def _connected(sim):
    bus = FeetechBus(sim.port, min_timeout_ms=200, retries=2, calibration=CAL)
    bus.connect()
    write_to_bus(CAL, bus)
    return bus


def test_plan_descends_straight_down_onto_the_target(plan):
    target = SIM_BASE.table_to_base((0.22, 0.17), FAST.grasp_height)
    close = next(w for w in plan.waypoints if w.label == "close")
    assert np.linalg.norm(gripper_position(close.joints_deg) - target) < 1e-3
    for w in plan.waypoints:
        if w.label in ("descend", "above target"):
            xy = gripper_position(w.joints_deg)[:2]
            assert np.linalg.norm(xy - target[:2]) < 1e-3  # vertical descent, no sideways sweep


def test_interpolation_respects_the_step_cap(plan):
    start = np.zeros(5)
    steps = interpolate(plan.waypoints, FAST, start, 10.0)
    prev = start
    for s in steps:
        assert np.abs(s.joints_deg - prev).max() <= FAST.max_step_deg + 1e-9
        prev = s.joints_deg
    assert np.allclose(steps[-1].joints_deg, plan.waypoints[-1].joints_deg)


def test_pick_sends_only_in_limit_goals_and_grasps_at_the_target(plan):
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _connected(sim)
        q0, g0 = joints_from_bus(bus, CAL)
        steps = interpolate(plan.waypoints, FAST, q0, g0)
        goals = goals_for(steps, CAL)
        grasp = {}

        def on_step(i, label):
            if label == "close" and not grasp:
                grasp["q"] = joints_from_bus(bus, CAL)[0]

        execute(bus, CAL, goals, FAST, [s.label for s in steps], on_step)
        bus.disconnect()
        log = sim.goal_log
        assert len(log) >= 6 * len(goals)
        by_id = {m.id: CAL.motors[m.name] for m in SO101_MOTORS}
        for mid, goal in log:
            assert by_id[mid].range_min <= goal <= by_id[mid].range_max
        for m in SO101_MOTORS:
            assert sim.register(m.id, "Torque_Enable") == 0
            assert sim.register(m.id, "Goal_Velocity") == FAST.velocity
    target = SIM_BASE.table_to_base((0.22, 0.17), FAST.grasp_height)
    # positions are read back within the reach tolerance (25 ticks ~ 2 deg), so allow a few mm
    assert np.linalg.norm(gripper_position(grasp["q"]) - target) < 0.01


@pytest.mark.parametrize(
    "fault,motor,error",
    [("silent", 3, MotorNotRespondingError), ("bad_checksum", 2, ChecksumError), ("overload", 6, MotorOverloadError)],
)
def test_fault_mid_motion_turns_torque_off_and_names_the_error(plan, fault, motor, error):
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _connected(sim)
        q0, g0 = joints_from_bus(bus, CAL)
        steps = interpolate(plan.waypoints, FAST, q0, g0)
        goals = goals_for(steps, CAL)
        sim.inject(motor, fault, after_goal_writes=8)
        with pytest.raises(error, match="motion stopped") as info:
            execute(bus, CAL, goals, FAST)
        assert 8 <= sim.motors[motor].goal_writes < len(goals)  # it stopped mid-motion
        name = next(m.name for m in SO101_MOTORS if m.id == motor)
        assert name in str(info.value)
        for m in SO101_MOTORS:
            if not (fault == "silent" and m.id == motor):  # a dead motor hears nothing
                assert sim.register(m.id, "Torque_Enable") == 0, m.name
        if fault in ("silent", "bad_checksum"):  # it cannot answer the read-back that would confirm it
            assert f"could not confirm torque off on motors {motor} ({name}): CUT THE ARM'S POWER" in str(info.value)
        else:
            assert "torque off confirmed on all motors" in str(info.value)
        bus.disconnect(disable_torque=False)


def test_keyboard_interrupt_turns_torque_off(plan):
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _connected(sim)
        q0, g0 = joints_from_bus(bus, CAL)
        goals = goals_for(interpolate(plan.waypoints, FAST, q0, g0), CAL)

        def ctrl_c(i, label):
            if i == 5:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            execute(bus, CAL, goals, FAST, on_step=ctrl_c)
        assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
        bus.disconnect()


def test_step_cap_guard_refuses_a_jump_from_the_current_pose(plan):
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _connected(sim)
        goals = goals_for(interpolate(plan.waypoints, FAST), CAL)  # starts at home, not where the arm is
        with pytest.raises(StepCapError, match="cap"):
            execute(bus, CAL, goals, FAST)
        assert sim.motors[1].goal_writes == 1  # only the hold-in-place goal went out
        bus.disconnect()


def test_goal_outside_calibrated_limits_is_refused_not_clipped():
    with pytest.raises(JointLimitError, match="elbow_flex.*outside"):
        CAL.goal_ticks({"elbow_flex": 120.0})


def test_unreachable_target_names_the_step():
    with pytest.raises(UnreachableError, match="above target.*not reachable"):
        plan_pick((0.20, 0.80), (0.30, 0.10), SIM_BASE, CAL, FAST)


def test_detection_to_table_point_and_no_detection():
    scene = render_scene((0.15, 0.12))
    table = calibrate_table(scene.image_bgr, DEFAULT_LAYOUT)
    rgb = scene.image_bgr[..., ::-1].copy()
    xy, rec = locate_target(rgb, ColourStandInDetector("box"), "box", table)
    assert np.linalg.norm(xy - np.array(scene.target_xy)) < 0.003
    with pytest.raises(NoDetectionError, match="'mug'.*detected: \\['box"):
        locate_target(rgb, ColourStandInDetector("box"), "mug", table)

    def many(_):
        return [{"category_id": 1, "name": "box", "bbox": [0, 0, 10, 10], "score": 0.3},
                {"category_id": 1, "name": "box", "bbox": [100, 50, 20, 10], "score": 0.9}]

    xy, rec = locate_target(rgb, many, "box", table)
    assert rec["score"] == 0.9
    assert np.allclose(xy, table.pixel_to_table([box_centre_pixel([100, 50, 20, 10])])[0])
    assert box_centre_pixel([100, 50, 20, 10]) == (109.5, 54.5)


def test_cli_pick_sim_end_to_end(capsys, monkeypatch):
    # the fallback --sim (no MuJoCo): the synthetic frame, the kinematic bus and the colour stand-in
    from clon.cli import main
    from clon.robot import run_pick

    monkeypatch.setattr(run_pick, "mujoco_available", lambda: False)
    rc = main(["robot", "pick", "--sim", "--object", "box", "--place", "0.30", "0.10", "--velocity", "3400",
               "--max-step-deg", "8", "--approach-height", "0.03"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "STAND-IN" in out and "FALLBACK: MuJoCo is not installed" in out
    mm = float(out.split("simulated grasp:")[1].split("mm from")[0].split(",")[-1])
    assert mm < 10.0


def test_cli_pick_dry_run_prints_trajectory_and_moves_nothing(capsys):
    from clon.cli import main

    rc = main(["robot", "pick", "--sim", "--dry-run", "--object", "box", "--place", "0.30", "0.10"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "dry run: nothing was moved" in out and "descend" in out and "goal ticks" in out
    rows = [ln for ln in out.splitlines() if ln.strip()[:1].isdigit() and "[" in ln]
    assert len(rows) > 20


def test_cli_pick_without_sim_needs_files(capsys):
    from clon.cli import main

    assert main(["robot", "pick", "--object", "box", "--place", "0.3", "0.1"]) == 2
    assert "--calibration" in capsys.readouterr().err


def test_joint_names_line_up():
    assert ARM_JOINTS == ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll")
    assert math.isclose(CAL.to_degrees("shoulder_pan", CAL.from_degrees("shoulder_pan", 33.0)), 33.0, abs_tol=0.1)


def test_locate_target_asks_the_detector_for_poses_only_with_the_intrinsics():
    """With K (and depth, mm) the detector gets them, so the runtime can add each detection's 6D pose."""
    scene = render_scene(target_xy=(0.22, 0.17))
    table = calibrate_table(scene.image_bgr, DEFAULT_LAYOUT)
    calls = []

    def detect(rgb, depth_mm=None, K=None):
        calls.append((depth_mm is not None, K is not None))
        return [{"name": "box", "bbox": [300, 200, 20, 20], "score": 0.9}]

    locate_target(scene.image_bgr[..., ::-1], detect, "box", table)
    locate_target(scene.image_bgr[..., ::-1], detect, "box", table, 0.0, np.ones((480, 640)), np.eye(3))
    assert calls == [(False, False), (True, True)]



class _StuckArm:
    """A bus whose shoulder never leaves 2000 (blocked), answering every status read."""

    def __init__(self) -> None:
        self.polls = 0

    def sync_read(self, register: str, names: list[str]) -> dict[str, int]:
        self.polls += register == "Present_Position"
        return {n: 0 if register == "Present_Load" else 2000 for n in names}


def test_motion_timeouts_count_the_arms_clock_not_the_wall_clock():
    """A simulated arm moves only while the simulation runs: on a starved host a wall-clock timeout fires on an
    arm that has not had the time to move. The wait measures its timeout on the clock ``execute`` is given."""
    from clon.robot.pick import _wait_reached

    goal = {"shoulder_pan": 2400}
    arm, ticks = _StuckArm(), iter(range(100_000))
    with pytest.raises(MotionError, match="after the timeout"):  # the arm's time runs 50 ms a poll
        _wait_reached(arm, goal, PickConfig(), 1.0, 0, 1, clock=lambda: 0.05 * next(ticks))
    assert 19 <= arm.polls <= 21  # 1 s of the arm's time, whatever the wall clock did meanwhile
    arm, times = _StuckArm(), iter([0.0] * 150 + [10.0] * 10)
    with pytest.raises(MotionError):  # paused for 150 reads (~0.5 s of wall time) under a 1 ms timeout
        _wait_reached(arm, goal, PickConfig(), 0.001, 0, 1, clock=lambda: next(times))
    assert arm.polls >= 148


class _StoppedArm:
    """A bus whose arm has stopped ``short`` ticks before every goal (the held object already on the table)."""

    def __init__(self, goal: dict[str, int], short: int) -> None:
        self.pos = {k: v - (short if k != "gripper" else 0) for k, v in goal.items()}

    def sync_read(self, register, names):
        return {n: 0 for n in names} if register == "Present_Load" else {n: self.pos[n] for n in names}


@pytest.mark.parametrize("short, contact, reached", [(30, True, True), (30, False, False), (90, True, False)])
def test_lowering_stops_where_the_object_meets_the_table(short, contact, reached):
    """Setting an object down that slid in the jaws: an arm stopped 30 ticks short counts as there (the jaws open
    on the table instead of pressing the object into it); out of the lower phase, or 90 ticks short (a blocked
    arm), it is a motion timeout."""
    from clon.robot.pick import MotionError, _wait_reached

    goal = {n: 2048 for n in (*ARM_JOINTS, "gripper")}
    wait = lambda: _wait_reached(_StoppedArm(goal, short), goal, FAST, 0.6, 0, 1, contact=contact)  # noqa: E731
    if reached:
        wait()
    else:
        with pytest.raises(MotionError, match="ticks from its goal"):
            wait()


def _mug_rim_grasp(centre=(0.20, 0.16)):
    from clon.robot.grasp import Opening
    from clon.robot.pick import choose_rim_grasp

    opening = Opening(centre, 0.041, 0.008, 0.100)
    return opening, choose_rim_grasp(opening, None, SIM_BASE, CAL)


def _axes(joints_deg):
    from clon.robot.kinematics import fk

    return fk(np.radians(joints_deg))


def test_a_rim_grasp_plans_a_tilted_pick_that_keeps_the_mug_upright_and_places_its_centre():
    from clon.robot.grasp import FIXED_JAW_FACE_M, JAW_GAP_M
    from clon.robot.kinematics import tool_point
    from clon.robot.pick import apply_grasp

    opening, g = _mug_rim_grasp()
    assert g.tilt_deg >= 20.0 and g.jaw_turn in (-1, 1)
    cfg = PickConfig()
    apply_grasp(cfg, g)
    plan = plan_pick(g.centre_table, (0.30, 0.10), SIM_BASE, CAL, cfg)
    close = next(w for w in plan.waypoints if w.label == "close")
    t = _axes(close.joints_deg)
    face = tool_point(t, np.array([-FIXED_JAW_FACE_M, 0.0, -0.0009]))
    centre = SIM_BASE.table_to_base(opening.centre, face[2])
    assert np.linalg.norm((face - centre)[:2]) < opening.outer_m - opening.wall_m  # the fixed jaw inside the rim
    moving = face - t[:3, 0] * dict(JAW_GAP_M)[cfg.gripper_open]
    assert np.linalg.norm((moving - centre)[:2]) > opening.outer_m  # the moving one outside
    up_in_gripper = t[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # the mug's axis, held
    carried = [w for w in plan.waypoints if w.label in ("descend", "lift", "above place", "lower", "retreat")]
    for w in carried:
        r = _axes(w.joints_deg)[:3, :3]
        assert abs(r[2, 0]) < 0.06  # the jaw axis level
        assert math.degrees(math.acos(min(1.0, (r @ up_in_gripper)[2]))) < 4.0  # the mug stays upright
    last_lower = [w for w in plan.waypoints if w.label == "lower"][-1]
    held = tool_point(_axes(last_lower.joints_deg), np.asarray(cfg.hold_offset))
    assert np.linalg.norm(held[:2] - SIM_BASE.table_to_base((0.30, 0.10))[:2]) < 1e-3  # the MUG's centre placed
    lift = [w for w in plan.waypoints if w.label == "lift"][-1]
    assert lift.xyz[2] - close.xyz[2] >= 0.04 - 1e-9  # a mug grasped at its rim is still lifted clear


def test_the_mask_grasp_pinches_a_rim_only_where_the_depth_shows_an_opening(monkeypatch):
    import clon.robot.pick as pick

    table = calibrate_table(render_scene((0.2, 0.16)).image_bgr, DEFAULT_LAYOUT)
    rec = {"name": "mug", "score": 1.0, "mask": np.ones((4, 4), bool)}
    rng = np.random.default_rng(0)
    a, r = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(0.039, 0.041, 3000)
    rim = np.c_[0.20 + r * np.cos(a), 0.16 + r * np.sin(a), np.full(3000, 0.10)]  # a mug seen from above: its rim
    inside = np.c_[0.20 + 0.6 * r * np.cos(a), 0.16 + 0.6 * r * np.sin(a), np.full(3000, 0.008)]  # and its bottom
    block = np.c_[rng.uniform(0.18, 0.22, 2000), rng.uniform(0.15, 0.17, 2000), np.full(2000, 0.03)]
    for pts, tilted in ((np.vstack([rim, inside]), True), (block, False)):
        monkeypatch.setattr(pick, "mask_points_3d", lambda *a, p=pts: p)
        g = pick.choose_grasp(rec, (0.2, 0.16), (4, 4), table, SIM_BASE, CAL, depth_m=np.ones((4, 4)), k=np.eye(3))
        assert (g.tilt_deg > 0) == tilted and (g.hold_offset is not None) == tilted
        if not tilted:
            assert g.height_m == pytest.approx(0.015) and g.width_m == pytest.approx(0.02, abs=2e-3)


def test_a_tilted_approach_needs_its_jaw_side_and_offsets_are_points():
    from clon.robot.pick import PickConfigError

    with pytest.raises(PickConfigError, match="jaw_turn"):
        PickConfig(approach_tilt_deg=20.0)
    with pytest.raises(PickConfigError, match="hold_offset"):
        PickConfig(hold_offset=(0.0, 0.5, 0.0))
    with pytest.raises(PickConfigError, match="approach_tilt_deg"):
        PickConfig(approach_tilt_deg=60.0, jaw_turn=1)
    assert PickConfig(approach_tilt_deg=20.0, jaw_turn=-1, descent_offset=(-0.02, 0.0, 0.0)).jaw_turn == -1
