"""Transient bus faults survive (bounded, counted retries); a persistently failing motor stops the arm."""

import pytest

from clon.robot.feetech.errors import ChecksumError, MotorNotRespondingError
from clon.robot.motor_calibration import default_calibration
from clon.robot.pick import PickConfig, execute, goals_for, interpolate, joints_from_bus, plan_pick
from clon.robot.sim.bus import SimBus
from clon.robot.sim.scene import SIM_BASE
from clon.robot.so101 import SO101_MOTORS

CAL = default_calibration()
FAST = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0, approach_height=0.03)
NAMES = [m.name for m in SO101_MOTORS]


def _bus(sim, retries=3):
    return sim.calibrated_bus(CAL, min_timeout_ms=50, retries=retries)


def _goals(bus):
    plan = plan_pick((0.22, 0.17), (0.30, 0.10), SIM_BASE, CAL, FAST)
    q0, g0 = joints_from_bus(bus, CAL)
    return goals_for(interpolate(plan.waypoints, FAST, q0, g0), CAL)


def test_full_pick_completes_at_5_percent_packet_loss():
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _bus(sim)
        goals = _goals(bus)
        sim.set_link(loss=0.04, corrupt=0.01, seed=1)  # 5 % of status packets lost or garbled
        execute(bus, CAL, goals, FAST)
        sim.set_link(0.0, 0.0)
        assert bus.disconnect() == []
        assert sim.dropped + sim.garbled > 10  # the faults really happened ...
        assert sum(bus.retry_counts.values()) >= sim.dropped + sim.garbled - 2  # ... and each cost a retry
        assert all(v == 0 for v in bus.failure_counts.values())
        assert sim.motors[6].goal_writes > 30  # the gripper got every goal: the pick ran to the end


def test_sim_link_rates_are_checked():
    sim = SimBus()
    with pytest.raises(ValueError, match="probabilities"):
        sim.set_link(loss=0.8, corrupt=0.5)


def test_pick_fails_cleanly_at_100_percent_loss_on_one_motor():
    with SimBus(speed=20000.0, time_scale=6.0) as sim:
        bus = _bus(sim)
        goals = _goals(bus)
        sim.set_link(loss=1.0, motor_id=3)
        with pytest.raises(MotorNotRespondingError, match="motion stopped") as info:
            execute(bus, CAL, goals, FAST)
        msg = str(info.value)
        assert "'elbow_flex' (id 3)" in msg and "after 4 attempts" in msg
        assert "could not confirm torque off on motors 3 (elbow_flex): CUT THE ARM'S POWER" in msg
        assert info.value.unconfirmed == ["elbow_flex"]
        for m in SO101_MOTORS:  # even the silent motor heard the torque-off (only its replies are lost)
            assert sim.register(m.id, "Torque_Enable") == 0, m.name
        assert sim.motors[3].goal_writes < len(goals)
        assert bus.failure_counts["elbow_flex"] >= 1 and bus.retry_counts["elbow_flex"] >= 3
        assert all(bus.failure_counts[n] == 0 for n in NAMES if n != "elbow_flex")
        bus.disconnect(disable_torque=False)


def test_single_read_garbled_twice_then_ok_is_retried_and_counted():
    with SimBus() as sim:
        bus = _bus(sim)
        seen = {"n": 0}

        def garble_two(reply: bytes) -> bytes:
            if reply and reply[2] == 2 and seen["n"] < 2:
                seen["n"] += 1
                return reply[:-1] + bytes([reply[-1] ^ 0xFF])
            return reply

        sim.reply_filter = garble_two
        assert bus.read("Present_Temperature", "shoulder_lift") == 30
        assert bus.retry_counts["shoulder_lift"] == 2 and bus.failure_counts["shoulder_lift"] == 0
        sim.reply_filter = None
        bus.disconnect()


def test_persistent_garbled_motor_outside_motion_turns_torque_off():
    with SimBus() as sim:
        bus = _bus(sim, retries=2)
        bus.enable_torque()
        sim.set_link(corrupt=1.0, motor_id=5)
        with pytest.raises(ChecksumError, match="'wrist_roll' \\(id 5\\).*after 3 attempts.*CUT THE ARM'S POWER"):
            bus.sync_read("Present_Position")
        assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
        bus.disconnect(disable_torque=False)
