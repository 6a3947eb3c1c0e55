"""Regressions from the arm audit, on the simulated bus: goals past the calibration, 0 = full speed,
a serial port lost mid-motion, bad CLI numbers and unreadable calibration files."""

import json
import termios

import pytest

from clon.errors import ClonError
from clon.robot.feetech.bus import FeetechBus
from clon.robot.feetech.errors import BusError, PortLostError
from clon.robot.motor_calibration import (
    CalibrationError,
    CalibrationRangeError,
    default_calibration,
    load_calibration,
    write_to_bus,
)
from clon.robot.feetech.control_table import RegisterValueError
from clon.robot.pick import MotionInterrupted, PickConfig, PickConfigError, execute
from clon.robot.so101 import SO101_MOTORS

CAL = default_calibration()  # shoulder_pan calibrated to [795, 3299]
CFG = PickConfig(velocity=3400, max_step_deg=8.0, max_gripper_step=50.0)
NAMES = [m.name for m in SO101_MOTORS]


def _bus(sim, factory_limits=False, **kw):
    """A connected bus; the motors store CAL (pre-flight refuses another arm's calibration) unless
    ``factory_limits``: their limit registers stay 0..4095, so only the bus's own checks stand in the way."""
    bus = FeetechBus(sim.port, min_timeout_ms=100, retries=1, calibration=CAL, **kw)
    bus.connect()
    if not factory_limits:
        write_to_bus(CAL, bus)
    return bus


def _ramp(joint: str, start: int, stop: int, step: int) -> list[dict[str, int]]:
    """Goals moving one joint by ``step`` ticks (within the step cap) from where every motor starts (2048)."""
    return [{**{n: 2048 for n in NAMES}, joint: v} for v in range(start + step, stop + 1, step)]


# ---- 1. the arm never leaves its calibration ------------------------------------------------------
def test_goal_past_calibration_is_refused_although_the_limit_registers_are_factory(sim):
    bus = _bus(sim, factory_limits=True)
    assert (sim.register(1, "Min_Position_Limit"), sim.register(1, "Max_Position_Limit")) == (0, 4095)
    goals = _ramp("shoulder_pan", 2048, 3599, 47)  # every step within the cap, the last one at 3599
    assert goals[-1]["shoulder_pan"] == 3599
    with pytest.raises(CalibrationRangeError, match=r"'shoulder_pan': goal 3317 ticks is outside .*\[795, 3299\]"):
        execute(bus, CAL, goals, CFG)
    assert all(goal <= 3299 for mid, goal in sim.goal_log if mid == 1)
    assert (1, 3599) not in sim.goal_log
    assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    bus.disconnect()


def test_every_goal_write_path_of_the_bus_is_checked(sim):
    bus = _bus(sim, factory_limits=True)
    with pytest.raises(CalibrationRangeError, match=r"'shoulder_pan': goal 3599 .*\[795, 3299\]"):
        bus.sync_write("Goal_Position", {"elbow_flex": 2048, "shoulder_pan": 3599})
    with pytest.raises(CalibrationRangeError, match="3599"):
        bus.write("Goal_Position", "shoulder_pan", 3599)
    with pytest.raises(CalibrationRangeError, match="3599"):
        bus.write("Goal_Position", 1, 3599)  # by id
    assert sim.goal_log == []  # nothing reached the motors, not even the in-range elbow goal
    # a stale out-of-range Goal_Position in a motor must not be activated by torque on
    sim.motors[1].set("Goal_Position", 3599)
    with pytest.raises(CalibrationRangeError, match="torque stays off"):
        bus.write("Torque_Enable", "shoulder_pan", 1)
    assert sim.register(1, "Torque_Enable") == 0
    bus.disconnect()


def test_uncalibrated_bus_refuses_goals_and_clamp_mode_is_opt_in(sim):
    bare = FeetechBus(sim.port, min_timeout_ms=100)
    bare.connect()
    with pytest.raises(CalibrationRangeError, match="no calibration"):
        bare.sync_write("Goal_Position", {"shoulder_pan": 2048})
    with pytest.raises(CalibrationRangeError, match="no calibration"):
        bare.enable_torque()
    bare.disconnect()
    clamped = _bus(sim, clamp_goals=True)
    clamped.sync_write("Goal_Position", {"shoulder_pan": 3599})
    assert clamped.read("Goal_Position", "shoulder_pan") == 3299  # a round trip: the sync write was handled
    assert sim.goal_log[-1] == (1, 3299)
    clamped.disconnect()


def test_torque_on_refused_where_the_joint_already_is_outside_its_range(sim):
    bus = _bus(sim)
    sim.move_by_hand(1, 3500)
    with pytest.raises(CalibrationRangeError, match="'shoulder_pan': goal 3500 .*move the joint back"):
        execute(bus, CAL, [{n: 2048 for n in NAMES}], CFG)
    assert sim.goal_log == [] and sim.register(1, "Torque_Enable") == 0
    bus.disconnect()


# ---- velocity / acceleration ----------------------------------------------------------------------
@pytest.mark.parametrize("field,value,match", [
    ("velocity", 0, r"Goal_Velocity: 0 is outside the STS3215's 1\.\.3400 .*no limit"),
    ("velocity", 3401, r"Goal_Velocity: 3401 is outside"),
    ("acceleration", 0, r"Acceleration: 0 is outside the STS3215's 1\.\.254"),
    ("acceleration", 999, r"Acceleration: 999 is outside"),
    ("max_step_deg", 0.0, r"max_step_deg = 0\.0 is outside \(0, 30\]"),
    ("max_step_deg", float("nan"), r"max_step_deg = nan"),
])
def test_motion_settings_are_validated(field, value, match):
    with pytest.raises(PickConfigError, match=match):
        PickConfig(**{field: value})


def test_velocity_zero_is_refused_by_execute_and_by_the_bus(sim):
    bus = _bus(sim)
    cfg = PickConfig()
    cfg.velocity = 0  # the dataclass is mutable: execute checks again
    with pytest.raises(PickConfigError, match="Goal_Velocity: 0"):
        execute(bus, CAL, [{n: 2048 for n in NAMES}], cfg)
    with pytest.raises(RegisterValueError, match="Goal_Velocity: 0"):
        bus.sync_write("Goal_Velocity", {n: 0 for n in NAMES})
    with pytest.raises(RegisterValueError, match="Acceleration: 255 .*1..254"):
        bus.write("Acceleration", "gripper", 255)
    assert sim.goal_log == [] and all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    bus.disconnect()


# ---- 2. the serial port goes away -----------------------------------------------------------------
def test_unplugged_mid_motion_is_a_bus_error_that_says_cut_the_power(sim):
    bus = _bus(sim)
    attempts = []
    torque_off = bus.torque_off_all
    bus.torque_off_all = lambda: attempts.append(1) or torque_off()

    def unplug(i, label):
        if i == 3:
            sim.unplug()

    with pytest.raises(PortLostError) as info:
        execute(bus, CAL, _ramp("shoulder_pan", 2048, 2448, 40), CFG, on_step=unplug)
    msg = str(info.value)
    assert isinstance(info.value, BusError) and "\n" not in msg
    assert "motion stopped (step 5/10)" in msg and sim.port in msg
    assert "could not confirm torque off on motors 1,2,3,4,5,6" in msg and "CUT THE ARM'S POWER" in msg
    assert attempts  # torque off was tried before the error left the bus
    assert info.value.unconfirmed == NAMES
    assert bus.disconnect() == NAMES  # never raises on a dead port


def test_port_lost_outside_a_motion_is_named_too(sim):
    bus = _bus(sim)
    sim.unplug()
    with pytest.raises(PortLostError, match="read Present_Position.*CUT THE ARM'S POWER"):
        bus.read("Present_Position", "elbow_flex")


def test_transient_termios_error_mid_motion_torque_off_confirmed_after_reopen(sim):
    bus = _bus(sim)

    def glitch(i, label):
        if i == 2:
            def flush():
                raise termios.error(5, "Input/output error")

            bus._port.ser.flush = flush  # the auditor's raw termios.error, from tcdrain

    with pytest.raises(PortLostError, match=r"termios.error \[Errno 5\].*torque off confirmed on all motors") as info:
        execute(bus, CAL, _ramp("shoulder_pan", 2048, 2448, 40), CFG, on_step=glitch)
    assert info.value.unconfirmed == []
    assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    bus.disconnect()


def test_ctrl_c_mid_motion_turns_torque_off_and_says_so(sim):
    bus = _bus(sim)

    def ctrl_c(i, label):
        if i == 2:
            raise KeyboardInterrupt

    with pytest.raises(MotionInterrupted, match=r"interrupted \(Ctrl-C\): motion stopped \(step 3/10\); "
                                                "torque off confirmed on all motors"):
        execute(bus, CAL, _ramp("shoulder_pan", 2048, 2448, 40), CFG, on_step=ctrl_c)
    assert all(sim.register(m.id, "Torque_Enable") == 0 for m in SO101_MOTORS)
    bus.disconnect()


# ---- 3. CLI numbers and files ---------------------------------------------------------------------
PICK = ["robot", "pick", "--sim", "--dry-run", "--object", "box", "--place", "0.30", "0.10"]


@pytest.mark.parametrize("flags,match", [
    (["--max-step-deg", "0"], "--max-step-deg 0.0: max_step_deg"),
    (["--max-step-deg", "-3"], "--max-step-deg -3.0"),
    (["--acceleration", "999"], "--acceleration 999: acceleration: Acceleration: 999 is outside the STS3215's 1..254"),
    (["--velocity", "0"], "--velocity 0: velocity: Goal_Velocity: 0"),
    (["--velocity", "20000"], "--velocity 20000"),
    (["--yaw", "nan"], "--yaw nan"),
    (["--grasp-height", "inf"], "--grasp-height inf"),
])
def test_cli_invalid_numbers_are_one_line_errors(capsys, flags, match):
    from clon.cli import main

    assert main(PICK + flags) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("clon: error: ") and match in err and "\n" not in err


def test_cli_non_finite_place_is_refused(capsys):
    from clon.cli import main

    assert main(["robot", "pick", "--sim", "--dry-run", "--object", "box", "--place", "nan", "0.1"]) == 2
    assert "--place" in capsys.readouterr().err


@pytest.mark.parametrize("content,match", [
    (b"\x89PNG\r\n\x1a\n\x00\xff\xfe", "a binary file, not UTF-8 text; expected LeRobot's calibration JSON"),
    (b"motor: 1", "not valid JSON .*expected LeRobot's calibration JSON"),
    (b"[1, 2, 3]", "expected a JSON object"),
    (b"[" * 100_000, "JSON nested too deeply|not valid JSON"),
    (json.dumps({n: [1, 2] for n in NAMES}).encode(), "'shoulder_pan' needs fields .* got list"),
])
def test_unreadable_calibration_file_is_named(tmp_path, capsys, content, match):
    path = tmp_path / "so101.json"
    path.write_bytes(content)
    with pytest.raises(CalibrationError, match=match) as info:
        load_calibration(path)
    assert str(path) in str(info.value)
    from clon.cli import main

    assert main(PICK + ["--calibration", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("clon: error: ") and str(path) in err and "\n" not in err


def test_errors_are_clon_errors():
    assert issubclass(PortLostError, ClonError) and issubclass(CalibrationRangeError, ClonError)
    assert issubclass(RegisterValueError, ClonError) and issubclass(MotionInterrupted, KeyboardInterrupt)


def test_short_status_packet_is_a_checksum_error_never_a_silent_position(sim):
    from clon.robot.feetech.errors import ChecksumError
    from clon.robot.sim.bus import status_packet

    bus = _bus(sim)
    sim.reply_filter = lambda reply: status_packet(3, 0, b"\x01")  # checksum-valid, 1 of the 2 bytes asked
    with pytest.raises(ChecksumError, match="'elbow_flex' .*short status packet for Present_Position: 1 of 2"):
        bus.read("Present_Position", "elbow_flex")
    sim.reply_filter = None
    bus.disconnect()


@pytest.mark.parametrize("flag", ["--table", "--base"])
def test_binary_table_or_base_file_is_named(tmp_path, capsys, monkeypatch, flag):
    # the synthetic --sim reads --table/--base as the real pick does (the MuJoCo --sim refuses them)
    from clon.cli import main
    from clon.robot import run_pick

    monkeypatch.setattr(run_pick, "mujoco_available", lambda: False)
    path = tmp_path / "t.json"
    path.write_bytes(b"\x00\xff\xfe\x89")
    assert main(PICK + [flag, str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("clon: error: ") and str(path) in err and "binary file" in err and "\n" not in err
