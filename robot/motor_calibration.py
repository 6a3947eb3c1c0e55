"""LeRobot's motor calibration for the SO-101 (servo homing offsets and ranges): its file, ticks <-> joint
angles, and the calibration procedure (``calibrate_motors``).

The file is LeRobot's own JSON (``{motor: {id, drive_mode, homing_offset, range_min, range_max}}``), so
an arm calibrated with ``lerobot-calibrate`` is reused as is, and a file written here works in LeRobot.
Angles use LeRobot's degrees mode, ``deg = (raw - (min + max) / 2) * 360 / 4095``: the middle of the
calibrated range is the zero of the so101_new_calib URDF, so these angles feed the kinematics directly.
The gripper is a percentage of its range (0 = closed, 100 = open), as LeRobot's RANGE_0_100.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Collection
from dataclasses import asdict, dataclass, field
from pathlib import Path

from clon.errors import ClonError
from clon.fileio import DuplicateKeyError, loads_json_strict, write_json_atomic
from clon.robot.feetech.control_table import MAX_TICK
from clon.robot.kinematics import GRIPPER_LIMITS_DEG, SO101_JOINTS
from clon.robot.so101 import MOTOR_NAMES, SO101_MOTORS

FULL_TURN_MOTORS = ("wrist_roll",)  # LeRobot records wrist_roll as a full turn 0..4095
HALF_TURN = MAX_TICK // 2  # 2047: Present_Position at the middle pose after homing
SEAM_BAND = 1024  # a sample-to-sample jump from the last quarter turn to the first one is a seam crossing


def homing_offset_for(raw: int) -> int:
    """Homing_Offset that puts raw encoder tick ``raw`` at Present_Position 2047 (LeRobot's half-turn homing),
    taken modulo one turn so a motor mounted at the 0/4095 seam still gets an offset the register holds
    (Present = raw - offset mod 4096; the register is sign-magnitude with 11 bits, so |offset| <= 2047)."""
    d = (int(raw) - HALF_TURN + 2048) % 4096 - 2048
    return max(-2047, min(2047, d))


OFFSET_LIMIT = 2047  # Homing_Offset is sign-magnitude with the sign in bit 11 (STS3215 memory table, address 31)


def _wrapped_offset(offset: int) -> int:
    """An offset taken modulo one turn into -2048..2047 (Present = raw - offset mod 4096 either way)."""
    return (int(offset) + 2048) % 4096 - 2048


def unwrap_range(c: "MotorCalibration") -> "MotorCalibration":
    """A range stored across the seam (range_min > range_max: min..4095 then 0..max) made contiguous by moving
    the zero: a shift ``s`` of the homing offset moves every Present tick by -s, so the same physical range and
    the same physical middle (the degrees zero) come out as one interval.

    The register holds every residue of the offset modulo 4096 but one (2048 = -2048, outside +-2047). The
    shift that puts the middle at 2047 and the one a tick below it both keep the range inside 0..4095 whenever
    it is not the full turn (span <= 4094 ticks), and they give two different residues, so one of them fits.
    A full turn (span 4095: every tick) is [0, 4095] at whichever shift fits; at the lower one its zero moves
    by one tick."""
    if c.range_min <= c.range_max:
        return c
    span = c.range_max + 4096 - c.range_min  # ticks from range_min up to range_max across the seam, 1..4095
    ideal = (c.range_min + span // 2 - HALF_TURN) % 4096
    shift = next(s for s in (ideal, ideal - 1) if abs(_wrapped_offset(c.homing_offset + s)) <= OFFSET_LIMIT)
    lo = (c.range_min - shift) % 4096
    hi = min(lo + span, MAX_TICK)
    if hi - lo < span:  # the full turn at the lower shift: still every tick
        lo, hi = 0, MAX_TICK
    return MotorCalibration(c.id, c.drive_mode, _wrapped_offset(c.homing_offset + shift), lo, hi)


class CalibrationError(ClonError):
    """A calibration file that is missing, malformed, or for another arm."""


class CalibrationMismatchError(CalibrationError):
    """The file does not match what the connected motors store (another arm, or re-calibrated since)."""


class JointLimitError(ClonError):
    """A joint goal outside the calibrated/URDF limits (never clipped silently)."""


class CalibrationRangeError(JointLimitError):
    """A Goal_Position outside the motor's calibrated [range_min, range_max] (or for an uncalibrated motor).

    The servos' own Min/Max_Position_Limit registers are not trusted for this: at factory values (0..4095)
    they let any goal through, so every goal is checked against the calibration before it is sent.
    """


@dataclass
class MotorCalibration:
    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int

    @property
    def mid(self) -> float:
        return (self.range_min + self.range_max) / 2.0

    @property
    def sign(self) -> int:
        return -1 if self.drive_mode else 1


_FIELDS = ("id", "drive_mode", "homing_offset", "range_min", "range_max")


@dataclass
class Calibration:
    motors: dict[str, MotorCalibration]
    source: str = "<memory>"
    notes: list[str] = field(default_factory=list)  # what parsing changed (a seam-crossing range re-homed)

    # ---- conversions -----------------------------------------------------------------------------
    def to_degrees(self, name: str, ticks: float) -> float:
        c = self.motors[name]
        return c.sign * (ticks - c.mid) * 360.0 / MAX_TICK

    def from_degrees(self, name: str, degrees: float) -> int:
        c = self.motors[name]
        return int(round(c.sign * degrees * MAX_TICK / 360.0 + c.mid))

    def gripper_to_percent(self, ticks: float) -> float:
        c = self.motors["gripper"]
        pct = (ticks - c.range_min) / (c.range_max - c.range_min) * 100.0
        return 100.0 - pct if c.drive_mode else pct

    def gripper_from_percent(self, percent: float) -> int:
        c = self.motors["gripper"]
        pct = 100.0 - percent if c.drive_mode else percent
        return int(round(c.range_min + pct / 100.0 * (c.range_max - c.range_min)))

    def joint_limits_deg(self, name: str) -> tuple[float, float]:
        """Allowed joint range: the calibrated range (in degrees) intersected with the URDF limits."""
        c = self.motors[name]
        a, b = sorted((self.to_degrees(name, c.range_min), self.to_degrees(name, c.range_max)))
        urdf = {j.name: (math.degrees(j.lower), math.degrees(j.upper)) for j in SO101_JOINTS}
        lo, hi = urdf.get(name, GRIPPER_LIMITS_DEG)
        return max(a, lo), min(b, hi)

    def goal_ticks(self, joints_deg: dict[str, float], gripper_percent: float | None = None) -> dict[str, int]:
        """Arm joint angles (deg) (+ gripper %) -> Goal_Position ticks, refusing anything out of limits."""
        out = {}
        for name, deg in joints_deg.items():
            lo, hi = self.joint_limits_deg(name)
            if not lo - 1e-6 <= deg <= hi + 1e-6:
                raise JointLimitError(
                    f"joint {name!r}: goal {deg:.2f} deg is outside its limits [{lo:.2f}, {hi:.2f}] deg "
                    f"(calibration {self.source} and the URDF)"
                )
            out[name] = self.from_degrees(name, deg)
        if gripper_percent is not None:
            if not 0.0 <= gripper_percent <= 100.0:
                raise JointLimitError(f"gripper: goal {gripper_percent:.1f}% is outside [0, 100]%")
            out["gripper"] = self.gripper_from_percent(gripper_percent)
        for name, tick in out.items():
            self.check_goal(name, tick)
        return out

    def check_goal(self, name: str, tick: object, clamp: bool = False) -> int:
        """A Goal_Position for motor ``name`` inside its calibrated range: refused (default) or clamped."""
        c = self.motors.get(name)
        if c is None:
            raise CalibrationRangeError(
                f"motor {name!r}: no calibrated range in {self.source} (it has {list(self.motors)}); goal refused"
            )
        bad = isinstance(tick, bool) or not isinstance(tick, (int, float)) or not math.isfinite(tick)
        if bad or int(tick) != tick:
            raise CalibrationRangeError(f"motor {name!r}: goal {tick!r} is not an integer tick; goal refused")
        tick = int(tick)
        if c.range_min <= tick <= c.range_max:
            return tick
        if clamp:
            return min(max(tick, c.range_min), c.range_max)
        raise CalibrationRangeError(
            f"motor {name!r}: goal {tick} ticks is outside its calibrated range [{c.range_min}, {c.range_max}] "
            f"({self.source}); refused, nothing was sent"
        )

    # ---- file ------------------------------------------------------------------------------------
    def to_json(self) -> dict:
        return {name: asdict(c) for name, c in self.motors.items()}

    def save(self, path: str | Path) -> Path:
        return write_json_atomic(path, self.to_json(), indent=4)


def parse_calibration(data: object, source: str = "<memory>") -> Calibration:
    """Validate LeRobot calibration JSON for an SO-101 (names, ids, value ranges)."""
    if not isinstance(data, dict):
        raise CalibrationError(f"{source}: expected a JSON object {{motor: {{...}}}}, got {type(data).__name__}")
    names = set(data)
    if names != set(MOTOR_NAMES):
        raise CalibrationError(
            f"{source}: this calibration is for another arm: motors {sorted(names)}, expected the SO-101's "
            f"{list(MOTOR_NAMES)} (missing {sorted(set(MOTOR_NAMES) - names)}, extra {sorted(names - set(MOTOR_NAMES))})"
        )
    motors = {}
    notes: list[str] = []
    for m in SO101_MOTORS:
        entry = data[m.name]
        if not isinstance(entry, dict) or set(_FIELDS) - set(entry):
            got = sorted(entry) if isinstance(entry, dict) else type(entry).__name__
            raise CalibrationError(
                f"{source}: motor {m.name!r} needs fields {list(_FIELDS)} (a JSON object), got {got}"
            )
        vals = {}
        for f in _FIELDS:
            v = entry[f]
            if isinstance(v, bool) or not isinstance(v, int):
                raise CalibrationError(f"{source}: {m.name}.{f} must be an integer, got {v!r}")
            vals[f] = v
        c = MotorCalibration(**vals)
        if c.id != m.id:
            raise CalibrationError(f"{source}: {m.name}.id is {c.id}, the SO-101 uses id {m.id} (file for another arm?)")
        if c.drive_mode not in (0, 1):
            raise CalibrationError(f"{source}: {m.name}.drive_mode must be 0 or 1, got {c.drive_mode}")
        if not -2047 <= c.homing_offset <= 2047:
            raise CalibrationError(f"{source}: {m.name}.homing_offset {c.homing_offset} outside [-2047, 2047]")
        if not (0 <= c.range_min <= MAX_TICK and 0 <= c.range_max <= MAX_TICK) or c.range_min == c.range_max:
            raise CalibrationError(
                f"{source}: {m.name} range [{c.range_min}, {c.range_max}] must be two different ticks in 0..{MAX_TICK}"
            )
        if c.range_min > c.range_max:  # the range crosses the 0/4095 seam: re-home so it is contiguous
            u = unwrap_range(c)
            notes.append(f"{m.name}: range [{c.range_min}, {c.range_max}] crosses the 0/4095 seam; re-homed to "
                         f"offset {u.homing_offset}, range [{u.range_min}, {u.range_max}] (store it with "
                         "--write-calibration)")
            c = u
        motors[m.name] = c
    cal = Calibration(motors, source)
    cal.notes = notes
    return cal


def load_calibration(path: str | Path) -> Calibration:
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(
            f"calibration file {str(path)!r} not found; run `clon robot calibrate --port PORT --out {path}` "
            "or pass LeRobot's file (~/.cache/huggingface/lerobot/calibration/robots/so101_follower/<id>.json)"
        )
    expected = "LeRobot's calibration JSON {motor: {id, drive_mode, homing_offset, range_min, range_max}}"
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise CalibrationError(f"{path}: a binary file, not UTF-8 text; expected {expected}") from None
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        data = loads_json_strict(text)
    except DuplicateKeyError as exc:  # json.loads would keep the last one: the file means two things
        raise CalibrationError(f"{path}: {exc} in one JSON object; each motor and field may appear once") from None
    except json.JSONDecodeError as exc:
        raise CalibrationError(f"{path}: not valid JSON ({exc}); expected {expected}") from None
    except RecursionError:
        raise CalibrationError(f"{path}: JSON nested too deeply; expected {expected}") from None
    return parse_calibration(data, str(path))


def default_calibration() -> Calibration:
    """A nominal calibration (zero offset, the URDF limits around tick 2047); for simulation only."""
    motors = {}
    for m in SO101_MOTORS:
        if m.name in FULL_TURN_MOTORS:
            lo, hi = 0, MAX_TICK
        elif m.name == "gripper":
            lo, hi = 2047 - 110, 2047 + 1025  # about -10 .. 100 deg of jaw
        else:
            joint = next(j for j in SO101_JOINTS if j.name == m.name)
            half = int(math.degrees(max(-joint.lower, joint.upper)) * MAX_TICK / 360.0) + 1
            lo, hi = HALF_TURN - half, HALF_TURN + half
        motors[m.name] = MotorCalibration(m.id, 0, 0, lo, hi)
    return Calibration(motors, "<nominal simulation calibration>")


# ---- bus side ------------------------------------------------------------------------------------
EPROM_RANGES = {  # what the STS3215 registers hold (memory table: addresses 31, 9, 11)
    "Homing_Offset": (-OFFSET_LIMIT, OFFSET_LIMIT),
    "Min_Position_Limit": (0, MAX_TICK),
    "Max_Position_Limit": (0, MAX_TICK),
}


def eprom_plan(cal: Calibration, motors: Collection[str]) -> list[tuple[str, str, int]]:
    """Every (motor, register, value) ``write_to_bus`` stores, each checked against what its register holds
    and the range contiguous, so a value that cannot be stored is refused before the first motor's EPROM is
    touched (a half-written arm would carry two calibrations)."""
    plan = []
    for name, c in cal.motors.items():
        who = f"calibration {cal.source}: motor {name!r}"
        if name not in motors:
            raise CalibrationError(f"{who} is not on this bus (it has {list(motors)}); nothing was written")
        values = (("Homing_Offset", c.homing_offset), ("Min_Position_Limit", c.range_min),
                  ("Max_Position_Limit", c.range_max))
        for register, value in values:
            lo, hi = EPROM_RANGES[register]
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise CalibrationError(f"{who}: {register} {value!r} cannot be stored (the register holds "
                                       f"{lo}..{hi}); nothing was written to any motor")
        if c.range_min >= c.range_max:
            raise CalibrationError(f"{who}: range [{c.range_min}, {c.range_max}] is not one interval (re-home it "
                                   "with unwrap_range first); nothing was written to any motor")
        plan += [(name, register, value) for register, value in values]
    return plan


def write_to_bus(cal: Calibration, bus) -> None:
    """Store offsets and limits in the motors' EPROM (torque must be off; LeRobot's write_calibration), after
    the whole plan is validated (``eprom_plan``)."""
    plan = eprom_plan(cal, bus.motors)
    bus.disable_torque()
    for name, register, value in plan:
        bus.write(register, name, value)


def check_against_bus(cal: Calibration, bus) -> None:
    """Refuse a file whose offsets/limits differ from the connected motors' (a file for another arm)."""
    diffs = []
    for name, c in cal.motors.items():
        for register, want in (
            ("Homing_Offset", c.homing_offset),
            ("Min_Position_Limit", c.range_min),
            ("Max_Position_Limit", c.range_max),
        ):
            got = bus.read(register, name)
            if got != want:
                diffs.append(f"{name}.{register}: file {want}, motor {got}")
    if diffs:
        raise CalibrationMismatchError(
            f"calibration {cal.source} does not match the arm on {bus.port_name}: " + "; ".join(diffs)
            + ". It was made for another arm (or the arm was recalibrated): run `clon robot calibrate`, or "
            "pass --write-calibration to store this file in the motors."
        )


def calibrate_motors(
    bus,
    wait_for_user: Callable[[str], None],
    recording_done: Callable[[], bool],
    on_sample: Callable[[dict[str, int]], None] | None = None,
    period_s: float = 0.02,
) -> Calibration:
    """LeRobot's SO-101 procedure: middle pose -> half-turn homing, then sweep every joint's range.

    ``wait_for_user(msg)`` blocks until the user confirms; ``recording_done()`` polls whether the user
    ended the range sweep (the CLI: Enter pressed). Results are written to the motors and returned.
    """
    names = list(bus.motors)
    bus.disable_torque()
    for name in names:
        bus.write("Operating_Mode", name, 0)
        bus.write("Homing_Offset", name, 0)
        bus.write("Min_Position_Limit", name, 0)
        bus.write("Max_Position_Limit", name, MAX_TICK)
    wait_for_user("Move the arm to the middle of its range of motion and press ENTER...")
    raw = bus.sync_read("Present_Position", names)
    offsets = {n: homing_offset_for(raw[n]) for n in names}
    for n in names:
        bus.write("Homing_Offset", n, offsets[n])
    sweep = [n for n in names if n not in FULL_TURN_MOTORS]
    wait_for_user(
        f"Move all joints except {list(FULL_TURN_MOTORS)} sequentially through their entire ranges of motion; "
        "press ENTER to start recording, and ENTER again to stop..."
    )
    pos = bus.sync_read("Present_Position", sweep)
    mins, maxs, prev = dict(pos), dict(pos), dict(pos)
    while True:
        pos = bus.sync_read("Present_Position", sweep)
        for n, v in pos.items():
            lo_hi = sorted((prev[n], v))
            if lo_hi[0] < SEAM_BAND and lo_hi[1] > MAX_TICK - SEAM_BAND:  # ~4095 <-> ~0: it crossed the seam
                raise CalibrationError(
                    f"joint {n!r} crossed the 0/4095 encoder seam during the sweep ({prev[n]} -> {v}): it moved more "
                    "than half a turn from the pose you called the middle, so its range cannot be one interval. "
                    "Run the calibration again with the arm in the middle of every joint's range"
                )
            prev[n] = v
            mins[n], maxs[n] = min(mins[n], v), max(maxs[n], v)
        if on_sample is not None:
            on_sample(pos)
        if recording_done():
            break
        time.sleep(period_s)
    flat = [n for n in sweep if maxs[n] - mins[n] < 50]
    if flat:
        raise CalibrationError(
            f"joint(s) {flat} barely moved during the range sweep (< 50 ticks); move each joint end to end"
        )
    motors = {}
    for m in SO101_MOTORS:
        if m.name not in bus.motors:
            continue
        lo, hi = (0, MAX_TICK) if m.name in FULL_TURN_MOTORS else (int(mins[m.name]), int(maxs[m.name]))
        motors[m.name] = MotorCalibration(m.id, 0, offsets[m.name], lo, hi)
    cal = Calibration(motors, f"<calibrated on {bus.port_name}>")
    write_to_bus(cal, bus)
    return cal
