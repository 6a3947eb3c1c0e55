"""LeRobot calibration JSON, ticks <-> degrees, the calibration procedure against the simulated bus."""

import json
import threading
import time

import pytest

from clon.robot.feetech.bus import FeetechBus
from clon.robot.motor_calibration import (
    CalibrationError,
    CalibrationMismatchError,
    calibrate_motors,
    check_against_bus,
    default_calibration,
    load_calibration,
    parse_calibration,
    write_to_bus,
)
from clon.robot.sim.bus import SimBus

# A file as LeRobot writes it for an SO-101 follower (values of a real-looking arm).
LEROBOT_FILE = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1470, "range_min": 758, "range_max": 3292},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 157, "range_min": 612, "range_max": 3401},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": 1105, "range_min": 891, "range_max": 3085},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": -1120, "range_min": 843, "range_max": 3185},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": -950, "range_min": 0, "range_max": 4095},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1321, "range_min": 2031, "range_max": 3490},
}


def test_lerobot_file_round_trips_unchanged(tmp_path):
    src = tmp_path / "so101_follower.json"
    src.write_text(json.dumps(LEROBOT_FILE, indent=4))
    cal = load_calibration(src)
    out = cal.save(tmp_path / "copy.json")
    assert json.loads(out.read_text()) == LEROBOT_FILE
    assert list(json.loads(out.read_text())) == list(LEROBOT_FILE)  # same motor order


def test_degrees_follow_lerobot_formula():
    cal = parse_calibration(LEROBOT_FILE)
    mid = (891 + 3085) / 2
    assert cal.to_degrees("elbow_flex", mid) == 0.0  # the URDF zero is mid-range
    assert cal.to_degrees("elbow_flex", mid + 4095 / 4) == pytest.approx(90.0)
    assert cal.from_degrees("elbow_flex", -45.0) == round(mid - 4095 / 8)
    flipped = json.loads(json.dumps(LEROBOT_FILE))
    flipped["elbow_flex"]["drive_mode"] = 1
    assert parse_calibration(flipped).to_degrees("elbow_flex", mid + 100) == pytest.approx(-100 * 360 / 4095)
    assert cal.gripper_to_percent(2031) == 0.0 and cal.gripper_to_percent(3490) == 100.0
    lo, hi = cal.joint_limits_deg("shoulder_pan")
    assert lo >= -110.0 and hi <= 110.0  # never wider than the URDF


@pytest.mark.parametrize(
    "edit,match",
    [
        (lambda d: d.pop("gripper"), "another arm.*missing \\['gripper'\\]"),
        (lambda d: d.update(left_arm_shoulder=d.pop("shoulder_pan")), "another arm"),
        (lambda d: d["elbow_flex"].update(id=7), "elbow_flex.id is 7"),
        (lambda d: d["wrist_flex"].update(range_min=5000), "wrist_flex range"),
        (lambda d: d["gripper"].update(homing_offset="12"), "gripper.homing_offset must be an integer"),
        (lambda d: d["shoulder_lift"].pop("drive_mode"), "shoulder_lift.*needs fields"),
    ],
)
def test_bad_or_foreign_calibration_is_named(tmp_path, edit, match):
    data = json.loads(json.dumps(LEROBOT_FILE))
    edit(data)
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(data))
    with pytest.raises(CalibrationError, match=match):
        load_calibration(path)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        load_calibration(tmp_path / "bad.json")


def test_file_for_another_arm_is_refused_by_the_motors():
    with SimBus(speed=20000.0) as sim:
        bus = FeetechBus(sim.port, min_timeout_ms=200, retries=2)
        bus.connect()
        write_to_bus(default_calibration(), bus)
        check_against_bus(default_calibration(), bus)  # same arm: accepted
        with pytest.raises(CalibrationMismatchError, match="shoulder_pan.Homing_Offset: file -1470, motor 0"):
            check_against_bus(parse_calibration(LEROBOT_FILE, "so101_follower.json"), bus)
        bus.disconnect()


def test_calibration_procedure_over_the_simulated_bus(tmp_path):
    """Scripted user: hold the arm at a middle pose, then sweep each joint while the procedure records."""
    middle = {1: 3000, 2: 1500, 3: 2500, 4: 2200, 5: 1000, 6: 2600}  # raw encoder ticks, offsets 0
    sweeps = {1: (-900, 1000), 2: (-1100, 1000), 3: (-1000, 950), 4: (-1000, 1000), 6: (-100, 1200)}
    with SimBus(speed=20000.0, initial_ticks=middle) as sim:
        bus = FeetechBus(sim.port, min_timeout_ms=200, retries=2)
        bus.connect()
        prompts = []
        done = threading.Event()

        def user(msg):
            prompts.append(msg)
            if len(prompts) == 2:  # start the sweep in the background: the "hand" moves the joints
                def sweep():
                    for mid, (lo, hi) in sweeps.items():
                        for d in (lo, hi, 0):
                            sim.move_by_hand(mid, 2047 + d)
                            time.sleep(0.06)
                    done.set()

                threading.Thread(target=sweep, daemon=True).start()

        cal = calibrate_motors(bus, user, done.is_set, period_s=0.005)
        assert "middle" in prompts[0]
        for mid, raw in middle.items():
            name = next(n for n, c in cal.motors.items() if c.id == mid)
            assert cal.motors[name].homing_offset == raw - 2047
            assert sim.register(mid, "Homing_Offset") == raw - 2047
        for mid, (lo, hi) in sweeps.items():
            name = next(n for n, c in cal.motors.items() if c.id == mid)
            assert (cal.motors[name].range_min, cal.motors[name].range_max) == (2047 + lo, 2047 + hi)
            assert sim.register(mid, "Min_Position_Limit") == 2047 + lo
        assert (cal.motors["wrist_roll"].range_min, cal.motors["wrist_roll"].range_max) == (0, 4095)
        check_against_bus(cal, bus)
        path = cal.save(tmp_path / "c.json")
        assert load_calibration(path).motors == cal.motors
        bus.disconnect()


@pytest.mark.parametrize("text,key", [
    # the elbow given twice: json.loads would silently keep the second (another arm's) entry
    (json.dumps(LEROBOT_FILE, indent=4)[:-2] + ',\n    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": 0, '
     '"range_min": 0, "range_max": 4095}\n}', "elbow_flex"),
    (json.dumps(LEROBOT_FILE).replace('"homing_offset": 1321', '"homing_offset": 1321, "homing_offset": -5'),
     "homing_offset"),  # one field of the gripper given twice
])
def test_duplicate_key_in_a_calibration_file_is_refused_naming_file_and_key(tmp_path, capsys, text, key):
    from clon.cli import main

    path = tmp_path / "so101_follower.json"
    path.write_text(text)
    with pytest.raises(CalibrationError, match=rf"^{path}: duplicate key '{key}' in one JSON object"):
        load_calibration(path)
    rc = main(["robot", "recover", "--port", "/dev/null-no-port", "--calibration", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and f"{path}: duplicate key '{key}'" in err
