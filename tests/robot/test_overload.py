"""Overload: load monitored during motion, torque off + named error, `clon robot recover`, a gripper that
grasps a rigid object at a torque limit instead of overloading (load driven by the simulated servos)."""

import time

import pytest

from clon.robot.feetech.errors import MotorOverloadError
from clon.robot.motor_calibration import default_calibration
from clon.robot.pick import PickConfig, PickConfigError, execute, goals_for, interpolate, joints_from_bus, plan_pick
from clon.robot.recover import RecoverError, recover
from clon.robot.sim.scene import SIM_BASE
from clon.robot.so101 import SO101_MOTORS
from clon.robot.telemetry import PreflightError, preflight

CAL = default_calibration()
FAST = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0, approach_height=0.03)


def _bus(sim):
    return sim.calibrated_bus(CAL, min_timeout_ms=100)


def _goals(bus):
    plan = plan_pick((0.22, 0.17), (0.30, 0.10), SIM_BASE, CAL, FAST)
    q0, g0 = joints_from_bus(bus, CAL)
    steps = interpolate(plan.waypoints, FAST, q0, g0)
    return goals_for(steps, CAL), [s.label for s in steps]


def test_gripper_grasps_a_rigid_object_at_its_torque_limit_without_overload(sim):
    bus = _bus(sim)
    goals, labels = _goals(bus)
    sim.set_obstacle(6, lo=2300)  # the object stops the jaw at ~32 % open; the plan closes to 0 %
    held = []

    def on_step(i, label):
        if label == "lift":
            held.append(sim.register(6, "Present_Load"))

    execute(bus, CAL, goals, FAST, labels, on_step)
    assert held and max(abs(v) for v in held) == FAST.gripper_torque_limit  # squeezing, saturated at 20 %
    assert sim.register(6, "Status") == 0  # the servo's 25 %/80 % protection never tripped
    assert sim.register(6, "Torque_Limit") == FAST.gripper_torque_limit
    bus.disconnect()


def test_grasp_torque_must_stay_below_the_gripper_overload_stop():
    with pytest.raises(PickConfigError, match="must stay below"):
        PickConfig(gripper_torque_limit=300)


def test_blocked_joint_stops_the_motion_and_recover_re_enables_at_reduced_torque(sim, tmp_path, capsys):
    from clon.cli import main

    bus = _bus(sim)
    goals, labels = _goals(bus)
    sim.set_obstacle(2, lo=2048 - 15, hi=2048 + 15)  # the shoulder runs into something
    with pytest.raises(MotorOverloadError, match=r"'shoulder_lift' \(id 2\) load \d+\.\d % > 70 %.*recover") as info:
        execute(bus, CAL, goals, FAST, labels)
    assert "motion stopped" in str(info.value) and "torque off confirmed on all motors" in str(info.value)
    assert sim.motors[2].goal_writes < len(goals)
    assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    assert sim.register(2, "Status") == 0  # stopped before the servo's own protection latched
    bus.disconnect()
    path = CAL.save(tmp_path / "cal.json")
    assert main(["robot", "recover", "--port", sim.port, "--calibration", str(path), "--wait", "0"]) == 0
    assert "torque on at 50 %" in capsys.readouterr().out
    for m in SO101_MOTORS:
        assert sim.register(m.id, "Torque_Enable") == 1
        assert sim.register(m.id, "Torque_Limit") == 500
        assert abs(sim.register(m.id, "Goal_Position") - sim.register(m.id, "Present_Position")) <= 1  # no jump
    assert abs(sim.register(2, "Present_Load")) < 100  # holding where it is, not pushing


def test_latched_servo_overload_refuses_preflight_and_recover_clears_it(sim):
    bus = _bus(sim)
    bus.write("Protection_Time", "elbow_flex", 5)  # 50 ms (10 ms units) so the trip comes quickly
    bus.enable_torque()
    sim.set_obstacle(3, hi=2060)
    bus.write("Goal_Position", "elbow_flex", 2200)
    deadline = time.monotonic() + 3.0
    while not sim.register(3, "Status") and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sim.register(3, "Status") == 32 and sim.register(3, "Torque_Enable") == 0  # tripped and unloaded
    with pytest.raises(PreflightError, match=r"'elbow_flex' \(id 3\): latched hardware error overload"):
        preflight(bus, CAL)
    before = recover(bus, CAL, wait_s=0.0, torque_limit=400)
    assert before["elbow_flex"] == ["overload"]
    assert sim.register(3, "Status") == 0 and sim.register(3, "Torque_Enable") == 1
    assert sim.register(3, "Torque_Limit") == 400
    bus.disconnect()


def test_recover_says_power_cycle_when_the_error_stays(sim):
    bus = _bus(sim)
    sim.inject(6, "overload")  # a gripper stuck in overload (LeRobot's "until a power cycle")
    waited = []
    with pytest.raises(RecoverError, match=r"'gripper' \(id 6\): overload.*Power-cycle"):
        recover(bus, CAL, wait_s=2.5, sleep=waited.append)
    assert waited == [2.5] and all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    bus.disconnect(disable_torque=False)
