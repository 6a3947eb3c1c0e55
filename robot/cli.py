"""`clon robot ...`: scan, status, recover, calibrate, sim-bus, table-calibrate, pick (SO-101 over a Feetech bus).

The ``clon`` CLI imports this module on every start-up, so only the standard library and clon's own
standard-library-only modules (``errors``, ``fileio``, the control table, the SO-101 motor list) are imported
at module level; numpy, OpenCV and the SDK load inside the handler of the subcommand that needs them.
"""

from __future__ import annotations

import argparse
import json
import math
import select
import sys
import time
from dataclasses import asdict

from clon import cli_args
from clon.errors import ClonError
from clon.fileio import write_image_atomic
from clon.robot.feetech.control_table import BAUDRATES
from clon.robot.so101 import SO101_MOTORS
from clon.runtime.cli import MAX_KEPT_PER_PROMPT

BAUD_HELP = "bus baud rate (SO-101 default 1000000)"


def _add_port(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--port", required=required, help="serial port of the arm's bus adapter, e.g. /dev/ttyACM0")
    p.add_argument("--baudrate", type=int, default=1_000_000, help=BAUD_HELP)


def register(sub) -> None:
    robot = sub.add_parser(
        "robot",
        help="SO-101 arm: bus scan, calibration, camera-table calibration, pick-and-place",
        description="Drive an SO-101 arm (6 Feetech STS3215 servos) over serial: scan the bus, calibrate "
        "(LeRobot's file format), calibrate the top-down camera to the table, and pick a detected object.",
    )
    rsub = robot.add_subparsers(dest="robot_command", metavar="ROBOT_COMMAND", required=True)
    _add_scan(rsub)
    _add_status(rsub)
    _add_recover(rsub)
    _add_calibrate(rsub)
    _add_sim_bus(rsub)
    _add_table_calibrate(rsub)
    _add_pick(rsub)


def _add_scan(rsub) -> None:
    p = rsub.add_parser("scan", help="list the motors answering on the bus",
                        description="Broadcast-ping the bus and list every motor (id, model, SO-101 name). "
                        "With --all-baudrates every supported rate is tried.")
    _add_port(p)
    p.add_argument("--all-baudrates", action="store_true", help="try every STS3215 baud rate")
    p.set_defaults(func=_scan)


def _add_status(rsub) -> None:
    p = rsub.add_parser("status", help="per-motor telemetry and the pre-flight verdict (one table, or --json)",
                        description="Read every motor once: position, temperature, voltage, load, current, moving, "
                        "torque, latched hardware-error bits and the bus's retry counts, then the pre-flight check "
                        "that `pick` runs before moving (over-temperature, supply voltage, latched errors, and with "
                        "--calibration a file that does not match the motors). Torque is left as it is. "
                        "Exit status 1 when the arm would be refused.")
    _add_port(p)
    p.add_argument("--calibration", help="LeRobot calibration JSON to check against the motors")
    p.add_argument("--json", action="store_true", help="print JSON (one object per refresh)")
    p.add_argument("--watch", type=_count, default=1, metavar="N", help="refresh N times (1-10000)")
    p.add_argument("--interval", type=float, default=0.5, help="seconds between refreshes with --watch")
    p.set_defaults(func=_status)


def _add_recover(rsub) -> None:
    p = rsub.add_parser("recover", help="after an overload: torque off, wait, clear, re-enable at a reduced torque",
                        description="The way out of an overload: torque off on every motor (this releases the "
                        "STS3215's tripped protection), wait --wait seconds, check that no error bit is still "
                        "latched (if one is: power-cycle the arm), run the pre-flight check, then torque back on "
                        "at --torque-limit, holding the current pose. --no-enable leaves torque off.")
    _add_port(p)
    p.add_argument("--calibration", required=True, help="LeRobot calibration JSON of the arm")
    p.add_argument("--wait", type=float, default=5.0, help="seconds to wait with torque off (default 5)")
    p.add_argument("--torque-limit", type=int, default=50, metavar="PCT",
                   help="Torque_Limit after recovery, %% of the maximum torque (default 50)")
    p.add_argument("--no-enable", action="store_true", help="clear only; leave torque off")
    p.set_defaults(func=_recover)


def _add_calibrate(rsub) -> None:
    p = rsub.add_parser("calibrate", help="interactive LeRobot-style calibration, writes LeRobot's JSON",
                        description="LeRobot's SO-101 procedure: put the arm in the middle of its range (ENTER), "
                        "then move every joint through its full range (ENTER to stop). Offsets and limits are "
                        "written to the motors and to --out (LeRobot's calibration JSON, reusable in LeRobot).")
    _add_port(p)
    p.add_argument("--out", required=True, help="calibration JSON to write")
    p.add_argument("--no-configure", action="store_true",
                   help="skip LeRobot's motor configuration (return delay 0, acceleration 254, P=16 I=0 D=32)")
    p.set_defaults(func=_calibrate)


def _add_sim_bus(rsub) -> None:
    p = rsub.add_parser("sim-bus", help="start a simulated STS3215 bus on a pseudo-terminal and print its port",
                        description="Six simulated STS3215 motors (ids 1-6) behind a pty, speaking the real "
                        "protocol; use the printed port with every other `clon robot` command. Ctrl-C stops it.")
    p.add_argument("--baudrate", type=int, default=1_000_000, help=BAUD_HELP)
    p.add_argument("--speed", type=float, default=3000.0, help="motor speed when Goal_Velocity is 0 (ticks/s)")
    p.add_argument("--fault", action="append", default=[], metavar="ID:KIND[@N]",
                   help="inject a fault: KIND is silent, bad_checksum, overload (until a power cycle) or tripped "
                        "(overload protection latched until torque off); @N = after N goal writes")
    p.add_argument("--calibrated", action="store_true",
                   help="store the nominal calibration in the motors (use with --calibration of `pick`: see README)")
    p.add_argument("--calibration-out", help="also write that nominal calibration as LeRobot JSON here")
    p.set_defaults(func=_sim_bus)


def _add_table_calibrate(rsub) -> None:
    p = rsub.add_parser("table-calibrate", help="camera-to-table homography from ArUco markers",
                        description="Detect the ArUco markers of --layout in one top-down frame, fit the pixel -> "
                        "table homography, save it (--out) and a check image with the markers and table grid. "
                        "--base-xyz/--base-yaw save where the robot base stands on the table (a separate file).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--image", help="frame from the fixed top-down camera")
    src.add_argument("--camera", type=int, help="OpenCV camera index to grab the frame from")
    p.add_argument("--layout", help="marker layout JSON {dictionary, marker_size_m, markers: {id: [x, y]}} "
                   "(default: ids 0-3 DICT_4X4_50 at the corners of a 0.40 x 0.30 m area)")
    p.add_argument("--out", required=True, help="table calibration JSON to write")
    p.add_argument("--check", help="check image to write (PNG/JPG)")
    p.add_argument("--base-xyz", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="table origin in the robot base frame (m)")
    p.add_argument("--base-yaw", type=float, default=0.0, help="table x axis angle in the base frame (deg)")
    p.add_argument("--base-out", help="base-to-table JSON to write (needs --base-xyz)")
    p.set_defaults(func=_table_calibrate)


def _add_pick(rsub) -> None:
    p = rsub.add_parser(
        "pick", help="detect an object, pick it and place it",
        description="Capture a frame, detect --object (local bundle, detection server, or the --sim stand-in), "
        "map the best box centre to the table, and run approach -> descend -> close -> lift -> place -> "
        "open -> home with speed, acceleration and per-step caps. Any fault or Ctrl-C turns torque off. "
        "--sim runs everything against a simulated bus and a synthetic top-down frame.",
    )
    p.add_argument("--object", required=True, help="name of the object to pick (as the detector names it)")
    p.add_argument("--place", type=float, nargs=2, metavar=("X", "Y"), required=True,
                   help="where to put it: table coordinates (m)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--image", help="top-down frame file")
    src.add_argument("--camera", type=int, help="OpenCV camera index")
    det = p.add_mutually_exclusive_group()
    det.add_argument("--bundle", help="CLON bundle: detect locally with the torch-free runtime")
    det.add_argument("--server", help="URL of a `clon serve` detection server")
    p.add_argument("--sim", action="store_true",
                   help="the MuJoCo SO-101 twin (the 'sim' extra): rendered RGB-D frame, table calibration from its "
                        "ArUco board, physics behind a simulated bus; --object block|box|duck or one of --objects SET. Detection by the CLON "
                        "runtime with --bundle, else a labelled ground-truth mask. Without MuJoCo: a synthetic "
                        "frame and a labelled colour stand-in")
    p.add_argument("--sim-target", type=float, nargs=2, default=(0.22, 0.17), metavar=("X", "Y"),
                   help="where the simulated scene puts the object (table m, --sim only)")
    p.add_argument("--sim-yaw", type=float, default=30.0, metavar="DEG",
                   help="the object's turn on the table (deg, MuJoCo --sim only)")
    p.add_argument("--sim-loss", type=_rate, default=0.0, metavar="P",
                   help="--sim only: drop each status packet with probability P (a noisy bus; retries recover)")
    p.add_argument("--objects", metavar="SET",
                   help="MuJoCo --sim: an onboarded object set whose meshes (SET/models/obj_XXXXXX.ply) the scene can "
                        "hold, each with convex collision pieces matching the rendered mesh")
    p.add_argument("--density", type=cli_args.positive_float(25000.0), default=500.0, metavar="KG_M3",
                   help="MuJoCo --sim: the object's density; its mass is density x mesh volume (default 500 kg/m^3)")
    p.add_argument("--sim-up", default="+z", choices=("+x", "-x", "+y", "-y", "+z", "-z"),
                   help="MuJoCo --sim with --objects: the model axis that points up on the table (default +z, BOP)")
    p.add_argument("--record", metavar="FILE.mp4", help="MuJoCo --sim: write the overhead camera's view of the pick")
    p.add_argument("--record-every", type=cli_args.int_range(1, 1000, what="a goal count"), default=2, metavar="N",
                   help="--record: one frame every N goals (default 2)")
    p.add_argument("--kept-per-prompt", type=cli_args.positive_float(MAX_KEPT_PER_PROMPT), default=None, metavar="K",
                   help="--bundle: calibrate the SAM 3 score threshold on the frame so ~K queries per prompt pass (as "
                        "`clon detect --kept-per-prompt`: for random-weight bundles, whose scores never reach 0.5)")
    _add_port(p, required=False)
    p.add_argument("--calibration", help="LeRobot calibration JSON of the arm (--sim: nominal)")
    p.add_argument("--table", help="table calibration from `table-calibrate` (--sim: from the synthetic frame)")
    p.add_argument("--base", help="base-to-table JSON (--sim: the simulated layout)")
    p.add_argument("--dry-run", action="store_true", help="print the planned joint trajectory, move nothing")
    p.add_argument("--min-score", type=float, default=0.0, help="ignore detections scoring below this")
    p.add_argument("--grasp-height", type=float, default=None,
                   help="gripper frame above the table when closing (m); default: half the object's height from "
                        "--depth, else 0.015")
    p.add_argument("--grasp-yaw", type=float, default=None, metavar="DEG",
                   help="direction the jaws close along, table frame (deg); default: across the mask's short side")
    p.add_argument("--grasp", choices=("auto", "pose", "mask"), default="auto",
                   help="plan the grasp in the object's frame from the detection's 6D pose (needs --bundle's model "
                        "points and --intrinsics; the MuJoCo --sim oracle carries the simulator's true pose) or across "
                        "the mask's short side; auto (default): the pose when the detection has one")
    p.add_argument("--place-yaw", type=float, default=None, metavar="DEG",
                   help="with a pose grasp: turn the wrist on the way so the object stands at this table yaw")
    p.add_argument("--depth", help="depth image aligned with the frame (.npy in m, or 16-bit PNG in mm)")
    p.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="camera intrinsics of the frame (px), for --depth")
    p.add_argument("--approach-height", type=float, default=0.04, help="start of the straight descent above it (m)")
    p.add_argument("--lift-height", type=float, default=0.10, help="carry height above the table (m)")
    p.add_argument("--yaw", type=float, default=None,
                   help="raw wrist roll (deg) instead of a jaw yaw chosen from the mask or --grasp-yaw")
    p.add_argument("--max-step-deg", type=float, default=4.0, help="largest joint change per goal (deg)")
    p.add_argument("--velocity", type=int, default=1500,
                   help="Goal_Velocity cap, 1-3400 ticks/s (the STS3215 register; 0 = unlimited is refused)")
    p.add_argument("--acceleration", type=int, default=50,
                   help="Acceleration register cap, 1-254 (x 100 ticks/s^2; 0 = no ramp is refused)")
    p.add_argument("--write-calibration", action="store_true",
                   help="store --calibration in the motors instead of refusing a mismatching arm")
    p.set_defaults(func=_pick)


def _rate(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a probability in [0, 1]")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= 10_000:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number of refreshes in 1..10000")
    return v


# ---- handlers -------------------------------------------------------------------------------------
def _scan(args) -> int:
    from clon.robot.feetech.bus import FeetechBus

    names = {m.id: m.name for m in SO101_MOTORS}
    rates = BAUDRATES if args.all_baudrates else (args.baudrate,)
    total = 0
    for baud in rates:
        bus = FeetechBus(args.port, baudrate=baud)
        bus.open()
        try:
            found = bus.scan()
        finally:
            bus.disconnect(disable_torque=False)
        for mid, model in found.items():
            print(f"{baud:>8} baud  id {mid:3d}  model {model:5d}  {names.get(mid, '(not an SO-101 id)')}")
        total += len(found)
    if total == 0:
        print(f"no motor answered on {args.port} at {', '.join(map(str, rates))} baud", file=sys.stderr)
        return 1
    missing = sorted(set(names) - set(found)) if not args.all_baudrates else []
    if missing:
        print(f"missing SO-101 motors: {[names[i] for i in missing]}", file=sys.stderr)
        return 1
    return 0


def _status(args) -> int:
    from clon.robot.feetech.bus import FeetechBus
    from clon.robot.motor_calibration import load_calibration
    from clon.robot.telemetry import calibration_problems, format_table, preflight_problems, read_telemetry

    if not (math.isfinite(args.interval) and 0.0 <= args.interval <= 60.0):
        raise ClonError(f"--interval {args.interval}: expected 0..60 seconds")
    cal = load_calibration(args.calibration) if args.calibration else None
    bus = FeetechBus(args.port, baudrate=args.baudrate, calibration=cal)
    bus.connect(check_error_bits=False)  # a latched error is what this command is for: show it, do not refuse it
    problems: list[str] = []
    try:
        for k in range(args.watch):
            if k:
                time.sleep(args.interval)
            tel = read_telemetry(bus)
            problems = preflight_problems(tel) + (calibration_problems(cal, bus) if cal is not None else [])
            if args.json:
                print(json.dumps({"motors": {n: asdict(t) for n, t in tel.items()}, "preflight": problems}), flush=True)
            else:
                print(format_table(tel))
                print("pre-flight: " + ("ok" if not problems else "REFUSED\n  " + "\n  ".join(problems)), flush=True)
    finally:
        bus.disconnect(disable_torque=False)  # a look, not a command: torque stays as it was
    return 1 if problems else 0


def _recover(args) -> int:
    from clon.robot.feetech.bus import FeetechBus
    from clon.robot.motor_calibration import load_calibration
    from clon.robot.recover import recover

    if not (math.isfinite(args.wait) and 0.0 <= args.wait <= 600.0):
        raise ClonError(f"--wait {args.wait}: expected 0..600 seconds")
    if not 1 <= args.torque_limit <= 100:
        raise ClonError(f"--torque-limit {args.torque_limit}: expected 1..100 %")
    cal = load_calibration(args.calibration)
    bus = FeetechBus(args.port, baudrate=args.baudrate, calibration=cal)
    bus.connect(check_error_bits=False)  # a fresh process meets the overload latched: reach the motors anyway
    try:
        before = recover(bus, cal, args.wait, args.torque_limit * 10, enable=not args.no_enable)
    except BaseException:
        bus.disconnect()
        raise
    for name, bits in before.items():
        print(f"{name:14s} before: {','.join(bits) or 'no error'}  now: clear")
    if args.no_enable:
        bus.close_checked()
        print("errors cleared; torque is off")
    else:
        bus.disconnect(disable_torque=False)  # the point was to hold the arm again
        print(f"errors cleared; torque on at {args.torque_limit} % holding the current pose")
    return 0


def _calibrate(args) -> int:
    from clon.robot.feetech.bus import FeetechBus
    from clon.robot.feetech.errors import TorqueOffError, torque_report
    from clon.robot.motor_calibration import calibrate_motors

    def wait(msg: str) -> None:
        input(msg)

    def enter_pressed() -> bool:
        ready, _, _ = select.select([sys.stdin], [], [], 0)
        if ready:
            sys.stdin.readline()
            return True
        return False

    def show(pos: dict) -> None:
        print("\r" + "  ".join(f"{n}={v:4d}" for n, v in pos.items()), end="", flush=True)

    bus = FeetechBus(args.port, baudrate=args.baudrate)
    bus.connect()
    try:
        if not args.no_configure:
            bus.configure_lerobot()
        cal = calibrate_motors(bus, wait, enter_pressed, show)
    except KeyboardInterrupt:
        print(f"\ncalibration interrupted (Ctrl-C); {torque_report(bus.disconnect(), bus.motors)}", file=sys.stderr)
        raise
    except BaseException:
        bus.disconnect()
        raise
    unconfirmed = bus.disconnect()
    if unconfirmed:
        raise TorqueOffError(f"closing {args.port!r}: {torque_report(unconfirmed, bus.motors)}")
    print()
    path = cal.save(args.out)
    for name, c in cal.motors.items():
        print(f"{name:14s} id {c.id}  homing_offset {c.homing_offset:5d}  range [{c.range_min}, {c.range_max}]")
    print(f"wrote {path} (LeRobot calibration format)")
    return 0


def _parse_fault(text: str) -> tuple[int, str, int]:
    from clon.robot.sim.bus import FAULTS

    try:
        ident, rest = text.split(":", 1)
        kind, _, after = rest.partition("@")
        if kind not in FAULTS:
            raise ValueError
        return int(ident), kind, int(after or 0)
    except ValueError:
        raise ClonError(f"--fault {text!r}: expected ID:KIND[@N] with KIND in {FAULTS}") from None


def _sim_bus(args) -> int:
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.sim.bus import SimBus

    if not (math.isfinite(args.speed) and 0 < args.speed <= 100_000):
        raise ClonError(f"--speed {args.speed}: expected a motor speed in (0, 100000] ticks/s")
    if args.baudrate not in BAUDRATES:
        raise ClonError(f"--baudrate {args.baudrate}: the STS3215 supports {list(BAUDRATES)}")
    faults = [_parse_fault(f) for f in args.fault]
    sim = SimBus(baudrate=args.baudrate, speed=args.speed)
    if args.calibrated or args.calibration_out:
        cal = default_calibration()
        for m in SO101_MOTORS:
            c = cal.motors[m.name]
            sm = sim.motors[m.id]
            sm.set("Homing_Offset", c.homing_offset)
            sm.set("Min_Position_Limit", c.range_min)
            sm.set("Max_Position_Limit", c.range_max)
        if args.calibration_out:
            print(f"nominal calibration: {cal.save(args.calibration_out)}", flush=True)
    port = sim.start()
    for ident, kind, after in faults:
        sim.inject(ident, kind, after)
    print(f"simulated SO-101 bus (6 x STS3215, {args.baudrate} baud) on: {port}", flush=True)
    print("use it as --port; Ctrl-C to stop", flush=True)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    return 0


def _grab(image: str | None, camera: int | None):
    from clon.robot.camera import capture_frame

    return capture_frame(image=image, camera=camera)


def _table_calibrate(args) -> int:
    from clon.robot.table_calibration import DEFAULT_LAYOUT, BaseToTable, MarkerLayout, calibrate_table, check_image

    if args.base_out and not args.base_xyz:
        raise ClonError("--base-out needs --base-xyz X Y Z (and --base-yaw)")
    layout = MarkerLayout.load(args.layout) if args.layout else DEFAULT_LAYOUT
    frame = _grab(args.image, args.camera)
    cal = calibrate_table(frame, layout)
    print(f"homography from markers {cal.marker_ids}: rms error {cal.rms_error_m * 1000:.2f} mm -> {cal.save(args.out)}")
    base = None
    if args.base_xyz:
        base = BaseToTable(tuple(args.base_xyz), args.base_yaw)
        if args.base_out:
            print(f"base-to-table transform -> {base.save(args.base_out)}")
    if args.check:
        print(f"check image -> {write_image_atomic(args.check, check_image(frame, cal, layout, base=base))}")
    return 0


def _pick(args) -> int:
    from clon.robot.pick import MotionInterrupted
    from clon.robot.run_pick import run_pick

    try:
        return run_pick(args)
    except MotionInterrupted as exc:  # Ctrl-C mid-motion: say whether torque is off before `clon: interrupted`
        print(f"clon: {exc}", file=sys.stderr)
        raise
