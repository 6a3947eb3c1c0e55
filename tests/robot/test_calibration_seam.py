"""Wrap-safe calibration: a motor mounted at the 0/4095 encoder seam, a sweep that crosses it, a file whose
range crosses it."""

import copy
import threading
import time

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from clon.robot.feetech.bus import FeetechBus
from clon.robot.motor_calibration import (
    Calibration,
    CalibrationError,
    MotorCalibration,
    calibrate_motors,
    check_against_bus,
    eprom_plan,
    homing_offset_for,
    parse_calibration,
    unwrap_range,
    write_to_bus,
)
from clon.robot.feetech.control_table import RegisterValueError, encode_register
from clon.robot.sim.bus import SimBus

MIDDLE = {1: 4095, 2: 12, 3: 2500, 4: 2200, 5: 1000, 6: 2600}  # shoulder_pan/lift mounted at the seam


def _calibrate(sim, sweeps):
    bus = FeetechBus(sim.port, min_timeout_ms=200)
    bus.connect()
    done, prompts = threading.Event(), []

    def user(msg):
        prompts.append(msg)
        if len(prompts) == 2:
            def sweep():
                for mid, path in sweeps.items():
                    for present in path:
                        sim.move_by_hand(mid, present)
                        time.sleep(0.05)
                done.set()

            threading.Thread(target=sweep, daemon=True).start()

    try:
        return calibrate_motors(bus, user, done.is_set, period_s=0.005), bus
    except BaseException:
        bus.disconnect()
        raise


def test_homing_offset_wraps_at_the_seam():
    assert homing_offset_for(4095) == -2047 and homing_offset_for(12) == -2035 and homing_offset_for(2047) == 0


def test_motor_mounted_at_the_seam_gets_a_contiguous_range():
    sweeps = {n: (2047 - 900, 2047 + 900, 2047) for n in (1, 2, 3, 4, 6)}
    with SimBus(speed=20000.0, initial_ticks=MIDDLE) as sim:
        cal, bus = _calibrate(sim, sweeps)
        pan = cal.motors["shoulder_pan"]
        assert pan.homing_offset == -2047 and (pan.range_min, pan.range_max) == (1147, 2947)
        assert cal.motors["shoulder_lift"].homing_offset == -2035
        sim.move_by_hand(1, 2947)
        assert int(sim.motors[1].actual) == 900  # raw: the calibrated range runs across raw 4095 -> 0
        check_against_bus(cal, bus)
        bus.disconnect()


def test_sweep_that_crosses_the_seam_is_refused_with_an_explanation():
    sweeps = {1: (2047 + 1500, 2047 + 1900, 100, 2047)}  # more than half a turn past the "middle"
    with SimBus(speed=20000.0, initial_ticks=MIDDLE) as sim:
        with pytest.raises(CalibrationError, match="'shoulder_pan' crossed the 0/4095 encoder seam.*middle"):
            _calibrate(sim, sweeps)


LEROBOT = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": 0, "range_min": 3500, "range_max": 500},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 0, "range_min": 900, "range_max": 3200},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": 0, "range_min": 900, "range_max": 3200},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": 0, "range_min": 900, "range_max": 3200},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": 0, "range_min": 0, "range_max": 4095},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 0, "range_min": 1900, "range_max": 3100},
}


def test_file_whose_range_crosses_the_seam_is_re_homed_contiguous():
    cal = parse_calibration(copy.deepcopy(LEROBOT), "so101_follower.json")
    pan = cal.motors["shoulder_pan"]
    assert (pan.homing_offset, pan.range_min, pan.range_max) == (2001, 1499, 2595)
    assert "crosses the 0/4095 seam" in cal.notes[0]
    assert abs(cal.to_degrees("shoulder_pan", 2047)) < 0.1  # the old wrapped middle (raw 4048) is 0 deg
    with SimBus(speed=20000.0, initial_ticks={1: 4048}) as sim:
        bus = FeetechBus(sim.port, min_timeout_ms=200, calibration=cal)
        bus.connect()
        write_to_bus(cal, bus)
        check_against_bus(cal, bus)
        assert bus.read("Present_Position", "shoulder_pan") == 2047
        bus.disconnect()


# ---- re-homing keeps every offset in the register's +-2047; the EPROM plan is checked before any write ------


def _raw(present: float, offset: int) -> float:
    """Raw encoder tick of a Present_Position (Present = raw - Homing_Offset mod 4096)."""
    return (present + offset) % 4096


def _assert_same_physical_range(c: MotorCalibration, u: MotorCalibration) -> None:
    span = c.range_max + 4096 - c.range_min
    assert -2047 <= u.homing_offset <= 2047
    encode_register("Homing_Offset", u.homing_offset)  # the register takes it
    assert 0 <= u.range_min < u.range_max <= 4095
    if span <= 4094:  # exactly the same ticks, end to end, and the same physical middle (the degrees zero)
        assert u.range_max - u.range_min == span
        assert _raw(u.range_min, u.homing_offset) == _raw(c.range_min, c.homing_offset)
        assert _raw(u.range_max, u.homing_offset) == _raw(c.range_max, c.homing_offset)
        assert _raw(u.mid, u.homing_offset) == _raw(c.range_min + span / 2, c.homing_offset)
    else:  # the full turn: every tick either way, the zero within one tick
        assert (u.range_min, u.range_max) == (0, 4095)
        moved = (_raw(u.mid, u.homing_offset) - _raw(c.range_min + span / 2, c.homing_offset)) % 4096
        assert min(moved, 4096 - moved) <= 1


def test_elbow_range_whose_centred_zero_needs_offset_2048_is_re_homed_one_tick_lower():
    data = copy.deepcopy(LEROBOT)
    data["elbow_flex"].update(range_min=3149, range_max=945)  # centring it exactly would need Homing_Offset 2048
    cal = parse_calibration(data, "elbow.json")
    elbow = cal.motors["elbow_flex"]
    assert (elbow.homing_offset, elbow.range_min, elbow.range_max) == (2047, 1102, 2994)
    assert any(n.startswith("elbow_flex: range [3149, 945] crosses") for n in cal.notes)
    with SimBus(speed=20000.0, initial_ticks={1: 4048, 3: 4095}) as sim:  # 4095: raw middle of 3149..945
        bus = FeetechBus(sim.port, min_timeout_ms=200, calibration=cal)
        bus.connect()
        write_to_bus(cal, bus)  # raised ValueError from the encoder after motors 1-2 were written
        check_against_bus(cal, bus)
        assert bus.read("Homing_Offset", "elbow_flex") == 2047
        assert abs(cal.to_degrees("elbow_flex", bus.read("Present_Position", "elbow_flex"))) < 0.1
        bus.disconnect()


_seam = st.integers(1, 4095).flatmap(lambda lo: st.tuples(st.just(lo), st.integers(0, lo - 1)))


@settings(max_examples=3000, deadline=None, derandomize=True, database=None)
@given(ends=_seam, offset=st.integers(-2047, 2047))
@example(ends=(3149, 945), offset=0)
@example(ends=(1, 0), offset=2047)  # the full turn whose centred zero needs 2048
@example(ends=(1, 0), offset=-2047)
@example(ends=(4095, 0), offset=0)  # two ticks
@example(ends=(2, 0), offset=2046)  # span 4094, centred zero at 2048: the widest range with the lower zero
def test_every_seam_crossing_range_re_homes_to_an_offset_the_register_holds(ends, offset):
    c = MotorCalibration(3, 0, offset, *ends)
    _assert_same_physical_range(c, unwrap_range(c))


def test_the_one_unstorable_residue_is_avoided_for_every_span():
    """For each span 1..4095 the offset is chosen so that centring the middle at 2047 would land on 2048,
    the one residue the register cannot hold: every span still re-homes (all 4095 of them)."""
    checked = 0
    for span in range(1, 4096):
        for range_min in {4095, 4096 - span}:  # the range ending at the seam's far side, or starting right at it
            range_max = range_min + span - 4096
            ideal = (range_min + span // 2 - 2047) % 4096
            offset = (2048 - ideal + 2048) % 4096 - 2048  # offset + ideal = 2048 (mod 4096)
            if offset == -2048:  # not a valid offset in the file itself
                continue
            c = MotorCalibration(3, 0, offset, range_min, range_max)
            _assert_same_physical_range(c, unwrap_range(c))
            checked += 1
    assert checked > 8000


@pytest.mark.parametrize("motor,field,value,match", [
    ("gripper", "homing_offset", 2048, r"'gripper': Homing_Offset 2048 cannot be stored \(the register holds "
                                       r"-2047\.\.2047\); nothing was written to any motor"),
    ("wrist_flex", "homing_offset", -3000, r"'wrist_flex': Homing_Offset -3000 cannot be stored"),
    ("gripper", "range_max", 4096, r"'gripper': Max_Position_Limit 4096 cannot be stored \(the register holds 0\.\.4095\)"),
    ("elbow_flex", "range_min", 3149, r"'elbow_flex': range \[3149, 945\] is not one interval"),
])
def test_no_eprom_write_happens_when_any_motors_plan_is_invalid(motor, field, value, match):
    cal = copy.deepcopy(parse_calibration(copy.deepcopy(LEROBOT), "plan.json"))
    if field == "range_min":
        cal.motors[motor].range_max = 945
    setattr(cal.motors[motor], field, value)
    with SimBus(speed=20000.0) as sim:
        bus = FeetechBus(sim.port, min_timeout_ms=200, calibration=cal)
        bus.connect()
        before = {m.id: (m.get("Homing_Offset"), m.get("Min_Position_Limit"), m.get("Max_Position_Limit"),
                         m.get("Torque_Enable"), m.get("Lock")) for m in sim.motors.values()}
        sent = sim.packets_seen
        with pytest.raises(CalibrationError, match=match):
            write_to_bus(cal, bus)
        assert sim.packets_seen == sent  # not one instruction reached the bus: no motor half-written
        assert before == {m.id: (m.get("Homing_Offset"), m.get("Min_Position_Limit"), m.get("Max_Position_Limit"),
                                 m.get("Torque_Enable"), m.get("Lock")) for m in sim.motors.values()}
        bus.disconnect()


def test_plan_lists_every_write_in_order_and_bus_refuses_an_unstorable_offset_by_name(sim):
    cal = parse_calibration(copy.deepcopy(LEROBOT), "plan.json")
    plan = eprom_plan(cal, {n: None for n in cal.motors})
    assert len(plan) == 18 and plan[:3] == [("shoulder_pan", "Homing_Offset", 2001),
                                            ("shoulder_pan", "Min_Position_Limit", 1499),
                                            ("shoulder_pan", "Max_Position_Limit", 2595)]
    with pytest.raises(CalibrationError, match="'gripper' is not on this bus"):
        eprom_plan(Calibration({"gripper": cal.motors["gripper"]}, "one.json"), {"elbow_flex": None})
    bus = FeetechBus(sim.port, min_timeout_ms=200)
    bus.connect()
    sent = sim.packets_seen
    with pytest.raises(RegisterValueError, match=r"motor 'elbow_flex': Homing_Offset=2048 cannot be written"):
        bus.write("Homing_Offset", "elbow_flex", 2048)
    assert sim.packets_seen == sent
    bus.disconnect()
