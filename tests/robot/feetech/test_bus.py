"""Feetech bus over the pty STS3215 simulator: the real scservo_sdk talks to it through pyserial."""

import pytest

from clon.robot.feetech.bus import FeetechBus
from clon.robot.feetech.errors import (
    BaudrateError,
    ChecksumError,
    MotorNotRespondingError,
    MotorOverloadError,
    PortBusyError,
    PortNotFoundError,
)
from clon.robot.motor_calibration import default_calibration
from clon.robot.cli import register  # noqa: F401  (the CLI module imports without heavy deps)
from clon.robot.feetech.control_table import (
    CONTROL_TABLE,
    MODEL_STS3215,
    decode_sign_magnitude,
    encode_sign_magnitude,
)
from clon.robot.sim.bus import SimBus, checksum, status_packet
from clon.robot.so101 import LEROBOT_BUS_CONFIG, LEROBOT_GRIPPER_CONFIG, MOTOR_NAMES


@pytest.fixture
def sim():
    with SimBus(speed=20000.0) as s:
        yield s


@pytest.fixture
def bus(sim):
    b = FeetechBus(sim.port, min_timeout_ms=200, retries=2)
    b.connect()
    yield b
    b.disconnect()


def test_scan_finds_six_sts3215(sim):
    b = FeetechBus(sim.port, min_timeout_ms=200)
    b.open()
    try:
        found = b.scan()
    finally:
        b.disconnect(disable_torque=False)
    assert found == {i: MODEL_STS3215 for i in range(1, 7)}


def test_cli_scan_lists_motors_by_name(sim, capsys):
    from clon.cli import main

    assert main(["robot", "scan", "--port", sim.port]) == 0
    out = capsys.readouterr().out
    for name in MOTOR_NAMES:
        assert name in out
    assert out.count("model   777") == 6


def test_sign_magnitude_round_trip_and_bit():
    for bit in (11, 15):
        for v in (-2047, -1, 0, 1, 2047):
            raw = encode_sign_magnitude(v, bit)
            assert decode_sign_magnitude(raw, bit) == v
            assert (raw >> bit) & 1 == (v < 0)
    assert encode_sign_magnitude(-5, 11) == 5 | 0x800
    with pytest.raises(ValueError):
        encode_sign_magnitude(4096, 11)


def test_status_packet_checksum_matches_brief_formula():
    pkt = status_packet(3, 0, bytes([0x00, 0x08]))
    assert pkt[:2] == b"\xff\xff" and pkt[3] == 4  # LEN = n_params + 2
    assert pkt[-1] == (~(3 + 4 + 0 + 0x00 + 0x08)) & 0xFF == checksum(pkt[2:-1])


def test_read_write_and_signed_homing_offset(bus, sim):
    bus.write("Homing_Offset", "elbow_flex", -300)
    assert bus.read("Homing_Offset", "elbow_flex") == -300
    raw = int.from_bytes(sim.motors[3].mem[31:33], "little")
    assert raw == 300 | (1 << 11)  # sign bit 11 on the wire
    # Present_Position = actual - offset
    assert bus.read("Present_Position", "elbow_flex") == 2048 + 300


def test_sync_write_moves_at_finite_speed_then_arrives(sim):
    slow = SimBus(speed=2000.0)
    with slow:
        b = FeetechBus(slow.port, min_timeout_ms=200, retries=2, calibration=default_calibration())
        b.connect()
        b.enable_torque()
        b.sync_write("Goal_Position", {"shoulder_pan": 3048, "gripper": 2548})
        first = b.sync_read("Present_Position")
        assert first["shoulder_pan"] < 3048  # 1000 ticks at 2000 ticks/s take 0.5 s
        import time

        time.sleep(0.7)
        pos = b.sync_read("Present_Position")
        assert pos["shoulder_pan"] == 3048 and pos["gripper"] == 2548
        assert pos["elbow_flex"] == 2048
        b.disconnect()
        assert all(slow.register(i, "Torque_Enable") == 0 for i in range(1, 7))  # torque off on disconnect


def test_lerobot_configuration_written(bus, sim):
    bus.configure_lerobot()
    for mid in range(1, 7):
        for reg, val in LEROBOT_BUS_CONFIG.items():
            assert sim.register(mid, reg) == val, reg
    for reg, val in LEROBOT_GRIPPER_CONFIG.items():
        assert sim.register(6, reg) == val
    assert sim.register(1, "Max_Torque_Limit") == 1000  # only the gripper is softened


def test_missing_port_is_named():
    with pytest.raises(PortNotFoundError, match="/dev/ttyNOPE"):
        FeetechBus("/dev/ttyNOPE").connect()


def test_busy_port_is_named(bus, sim):
    with pytest.raises(PortBusyError, match="in use"):
        FeetechBus(sim.port).connect()


def test_wrong_baudrate_says_which_one_works(sim):
    with pytest.raises(BaudrateError, match="at 500000 baud.*use --baudrate 1000000"):
        FeetechBus(sim.port, baudrate=500_000, min_timeout_ms=50).connect()


def test_silent_motor_named_on_connect(sim):
    sim.inject(4, "silent")
    with pytest.raises(MotorNotRespondingError, match="'wrist_flex' \\(id 4\\)"):
        FeetechBus(sim.port, min_timeout_ms=50, retries=0).connect()


def test_checksum_and_overload_errors_are_named(bus, sim):
    sim.inject(2, "bad_checksum")
    with pytest.raises(ChecksumError, match="shoulder_lift"):
        bus.sync_read("Present_Position")
    sim.clear_faults()
    sim.inject(5, "overload")
    with pytest.raises(MotorOverloadError, match="wrist_roll.*overload"):
        bus.read("Present_Position", "wrist_roll")


def test_control_table_matches_brief():
    expect = {"Torque_Enable": (40, 1), "Goal_Position": (42, 2), "Present_Position": (56, 2), "Lock": (55, 1),
              "Homing_Offset": (31, 2), "Min_Position_Limit": (9, 2), "Max_Position_Limit": (11, 2),
              "Return_Delay_Time": (7, 1), "Operating_Mode": (33, 1), "P_Coefficient": (21, 1),
              "Present_Current": (69, 2), "Moving": (66, 1)}
    for k, v in expect.items():
        assert CONTROL_TABLE[k] == v


def test_connect_names_the_way_out_of_a_latched_overload_or_skips_the_error_bits(sim):
    sim.inject(3, "tripped")  # the servo's protection latched before this process opened the port
    strict = FeetechBus(sim.port, min_timeout_ms=200)
    with pytest.raises(MotorOverloadError, match=r"'elbow_flex' \(id 3\) reports overload error \(ping\); "
                       r"`clon robot status --port /dev/pts/\d+` shows .*`clon robot recover` releases an overload"):
        strict.connect()
    assert strict.connected  # left open, so the caller's disconnect still turns torque off everywhere
    assert strict.disconnect() == [] and sim.register(3, "Status") == 0  # its torque-off write released it
    sim.inject(3, "tripped")
    lenient = FeetechBus(sim.port, min_timeout_ms=200)
    lenient.connect(check_error_bits=False)  # status/recover reach the motor without refusing it
    assert lenient.read("Status", "elbow_flex", check_error_bits=False) == 32
    with pytest.raises(MotorOverloadError):
        lenient.read("Present_Position", "elbow_flex")  # every other read still checks the error byte
    lenient.disconnect(disable_torque=False)
