"""`clon robot status` telemetry and the pre-flight check that refuses to move an unfit arm."""

import json
import time

import pytest

from clon.robot.motor_calibration import default_calibration
from clon.robot.feetech.control_table import ERRBIT_OVERHEAT
from clon.robot.pick import PickConfig, execute
from clon.robot.so101 import SO101_MOTORS
from clon.robot.telemetry import PreflightError, error_bits, preflight, read_telemetry

CAL = default_calibration()
NAMES = [m.name for m in SO101_MOTORS]
CFG = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0)


def _bus(sim):
    return sim.calibrated_bus(CAL, min_timeout_ms=100)


def test_telemetry_units_and_signed_load(sim):
    sim.motors[3].set("Present_Temperature", 41)
    sim.motors[3].set("Present_Voltage", 118)
    bus = _bus(sim)
    bus.enable_torque()
    sim.set_obstacle(3, lo=2000)  # elbow pushed down onto something 20 ticks below its goal
    bus.write("Goal_Position", "elbow_flex", 1980)
    time.sleep(0.05)
    t = read_telemetry(bus)["elbow_flex"]
    assert (t.temperature_c, t.voltage_v, t.position) == (41, 11.8, 2000)
    assert t.load_pct == -50.5 and t.current_ma == round(int(505 * 0.4) * 6.5, 1)
    assert t.errors == [] and not t.moving and t.torque and t.max_temperature_c == 70
    bus.disconnect()


def test_preflight_names_motor_and_value_and_nothing_moves(sim):
    bus = _bus(sim)
    sim.motors[2].set("Present_Temperature", 67)  # factory limit 70 C - 5 C margin
    sim.motors[4].set("Present_Voltage", 74)  # a 7.4 V leader supply on the follower
    sim.motors[6].set("Status", ERRBIT_OVERHEAT)  # latched
    with pytest.raises(PreflightError) as info:
        execute(bus, CAL, [{n: 2048 for n in NAMES}], CFG)
    msg = str(info.value)
    assert "motor 'shoulder_lift' (id 2): temperature 67 C >= 65 C" in msg
    assert "motor 'wrist_flex' (id 4): supply voltage 7.4 V outside 10.0..13.5 V" in msg
    assert "motor 'gripper' (id 6): latched hardware error overheat" in msg
    assert sim.goal_log == []  # refused before anything was sent
    bus.disconnect()


def test_preflight_refuses_a_calibration_the_motors_do_not_store(sim):
    bus = _bus(sim)
    bus.write("Homing_Offset", "wrist_flex", 123)
    with pytest.raises(PreflightError, match=r"'wrist_flex' \(id 4\): Homing_Offset is 123 on the bus, 0 in"):
        preflight(bus, CAL)
    bus.write("Homing_Offset", "wrist_flex", 0)
    assert set(preflight(bus, CAL)) == set(NAMES)
    bus.disconnect()


def test_error_bits_are_named():
    assert error_bits(0) == [] and error_bits(1 | 32) == ["overload", "input voltage"]


def test_cli_status_table_json_and_watch(sim, capsys):
    from clon.cli import main

    bus = _bus(sim)
    bus.disconnect()
    sim.motors[5].set("Present_Temperature", 33)
    assert main(["robot", "status", "--port", sim.port]) == 0
    out = capsys.readouterr().out
    assert "wrist_roll" in out and "33 C" in out and "retries" in out and "pre-flight: ok" in out
    assert main(["robot", "status", "--port", sim.port, "--json", "--watch", "2", "--interval", "0"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 2 and rows[0]["motors"]["wrist_roll"]["temperature_c"] == 33
    assert set(rows[0]["motors"]["gripper"]) >= {"position", "voltage_v", "load_pct", "current_ma", "moving",
                                                  "errors", "retries"}
    sim.motors[1].set("Present_Voltage", 150)
    assert main(["robot", "status", "--port", sim.port]) == 1
    assert "'shoulder_pan' (id 1): supply voltage 15.0 V" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["robot", "status", "--port", sim.port, "--watch", "0"])
