"""Open-loop top-down pick-and-place (paper appendix: box centre -> table point -> IK -> down-to-surface).

``plan_pick`` turns a table point into waypoints (home, above, descend, close, lift, above place,
descend, open, lift, home); straight vertical segments are solved by IK every centimetre. ``interpolate``
splits them so no joint changes more than ``max_step_deg`` per goal. ``execute`` streams the goals over
the bus with speed/acceleration caps, checks every goal against the calibrated range and the step cap
before it is sent, and turns torque off on any exception or Ctrl-C before re-raising, saying whether
that could be confirmed.
"""

from __future__ import annotations

import math
import termios
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from clon.errors import ClonError
from clon.robot.feetech.errors import BusError, MotorOverloadError, PortLostError, torque_report
from clon.robot.motor_calibration import Calibration, CalibrationRangeError
from clon.robot.feetech.control_table import MAX_TICK, RegisterValueError, check_motion_register
from clon.robot.grasp import (
    GraspChoice,
    grasp_height_from_depth,
    mask_grasp_axis,
    record_mask,
    roll_for_jaw_yaw,
    table_yaw_to_base,
)
from clon.robot.kinematics import DOWN, GRASP_POINT, UnreachableError, fk, solve_ik, tool_point
from clon.robot.so101 import ARM_JOINTS, ARM_OVERLOAD_PCT, GRIPPER_GRASP_TORQUE_LIMIT, GRIPPER_OVERLOAD_PCT
from clon.robot.table_calibration import BaseToTable, TableCalibration
from clon.robot.telemetry import preflight

DetectionSource = Callable[[np.ndarray], list[dict]]  # rgb -> runtime records


def bundle_label(bundle: str, random_weights: bool, source: str = "sam3") -> str:
    """What `clon robot pick --bundle` prints as its detector: says RANDOM WEIGHTS when the bundle has them."""
    label = f"CLON runtime (bundle {bundle}, proposals: {source})"
    if random_weights:
        label += " - RANDOM WEIGHTS: its detections are meaningless, the pick will likely miss"
    return label


class NoDetectionError(ClonError):
    pass


class MotionError(ClonError):
    """The arm did not reach a goal in time (blocked, overloaded, or speed cap too low)."""


class StepCapError(ClonError):
    pass


class PickConfigError(ClonError):
    """A motion setting out of its allowed range (``field`` names it, so the CLI can name the flag)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(message)
        self.field = field


class MotionInterrupted(KeyboardInterrupt):
    """Ctrl-C during a motion, after torque off was attempted; the message says whether it was confirmed."""


# Allowed ranges of the float settings: (low, high, low inclusive). The step caps are what keeps a goal
# stream smooth: 0 would divide by zero and more than 30 deg (or the whole gripper range) per goal
# defeats the purpose of a cap.
_FLOAT_RANGES: dict[str, tuple[float, float, bool]] = {
    "grasp_height": (0.0, 0.5, True),
    "approach_height": (0.0, 0.5, True),
    "lift_height": (0.0, 0.5, True),
    "place_height": (0.0, 0.5, True),
    "gripper_open": (0.0, 100.0, True),
    "gripper_closed": (0.0, 100.0, True),
    "yaw_deg": (-180.0, 180.0, True),
    "max_step_deg": (0.0, 30.0, False),
    "max_gripper_step": (0.0, 100.0, False),
    "linear_step": (0.0, 0.1, False),
    "overload_pct": (0.0, 100.0, False),
    "gripper_overload_pct": (0.0, 100.0, False),
}


@dataclass
class PickConfig:
    grasp_height: float = 0.015  # m, gripper frame above the table top when closing
    approach_height: float = 0.04  # m above the grasp point; the descent from there is straight down
    lift_height: float = 0.10  # m above the table after grasping
    place_height: float = 0.03  # m above the table when releasing
    gripper_open: float = 70.0  # % of the calibrated gripper range
    gripper_closed: float = 0.0
    yaw_deg: float = 0.0  # jaw yaw (wrist roll preference)
    max_step_deg: float = 4.0  # per-goal joint change cap
    max_gripper_step: float = 20.0  # % per goal
    velocity: int = 1500  # Goal_Velocity cap, ticks/s (about 130 deg/s)
    acceleration: int = 50  # Acceleration register cap (x 100 ticks/s^2 on the STS3215)
    linear_step: float = 0.01  # m between IK solutions on vertical segments
    tolerance_ticks: int = 25  # a goal counts as reached within this
    home_xyz: tuple[float, float, float] = (0.17, 0.0, 0.14)  # base frame, gripper pointing down
    overload_pct: float = ARM_OVERLOAD_PCT  # |Present_Load| that stops the motion (arm joints)
    gripper_overload_pct: float = GRIPPER_OVERLOAD_PCT
    gripper_torque_limit: int = GRIPPER_GRASP_TORQUE_LIMIT  # Torque_Limit while gripping (0.1 %)

    def __post_init__(self) -> None:
        validate_config(self)


def validate_config(cfg: PickConfig) -> None:
    """Refuse any setting the arm cannot honour safely; velocity/acceleration against the STS3215 registers."""
    for name, (lo, hi, lo_ok) in _FLOAT_RANGES.items():
        v = getattr(cfg, name)
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or not (lo <= v if lo_ok else lo < v) or v > hi:
            raise PickConfigError(name, f"{name} = {v!r} is outside {'[' if lo_ok else '('}{lo:g}, {hi:g}]")
    for name, register in (("velocity", "Goal_Velocity"), ("acceleration", "Acceleration")):
        try:
            check_motion_register(register, getattr(cfg, name))
        except RegisterValueError as exc:
            raise PickConfigError(name, f"{name}: {exc}") from None
    t = cfg.tolerance_ticks
    if isinstance(t, bool) or not isinstance(t, int) or not 1 <= t <= 200:
        raise PickConfigError("tolerance_ticks", f"tolerance_ticks = {t!r} is outside 1..200 ticks")
    g = cfg.gripper_torque_limit
    if isinstance(g, bool) or not isinstance(g, int) or not 1 <= g <= 1000:
        raise PickConfigError("gripper_torque_limit", f"gripper_torque_limit = {g!r} is outside 1..1000 (0.1 %)")
    if g / 10.0 >= cfg.gripper_overload_pct:
        raise PickConfigError("gripper_torque_limit", f"gripper_torque_limit {g / 10:g} % must stay below "
                              f"gripper_overload_pct {cfg.gripper_overload_pct:g} %, or every firm grasp is an overload")
    if len(cfg.home_xyz) != 3 or not all(math.isfinite(float(v)) for v in cfg.home_xyz):
        raise PickConfigError("home_xyz", f"home_xyz = {cfg.home_xyz!r} must be 3 finite numbers (m)")


@dataclass
class Waypoint:
    label: str
    joints_deg: np.ndarray  # 5 arm joints
    gripper: float  # %
    xyz: np.ndarray | None = None  # base-frame gripper position the IK was asked for


@dataclass
class Step:
    joints_deg: np.ndarray
    gripper: float
    label: str


@dataclass
class PickPlan:
    target_table: tuple[float, float]
    place_table: tuple[float, float]
    waypoints: list[Waypoint] = field(default_factory=list)


# ---- perception -> table -------------------------------------------------------------------------
def box_centre_pixel(bbox: Sequence[float]) -> tuple[float, float]:
    """[x, y, w, h] (pixel edges, COCO) -> centre in OpenCV pixel-centre coordinates (as ArUco corners)."""
    x, y, w, h = (float(v) for v in bbox)
    return x + w / 2.0 - 0.5, y + h / 2.0 - 0.5


def locate_target(rgb: np.ndarray, detect: DetectionSource, name: str, table: TableCalibration,
                  min_score: float = 0.0) -> tuple[np.ndarray, dict]:
    """The best-scoring detection named ``name`` -> its box centre on the table (m, table frame)."""
    height, width = rgb.shape[:2]
    table.check_image_size(width, height)
    records = detect(rgb)
    wanted = name.strip().lower()
    hits = [r for r in records if str(r.get("name", "")).lower() == wanted and float(r.get("score", 0)) >= min_score]
    if not hits:
        seen = sorted({f"{r.get('name')} ({float(r.get('score', 0)):.2f})" for r in records})
        raise NoDetectionError(
            f"no detection of {name!r} (score >= {min_score}) in the frame; detected: {seen or 'nothing'}"
        )
    best = max(hits, key=lambda r: float(r["score"]))
    uv = box_centre_pixel(best["bbox"])
    return table.pixel_to_table([uv])[0], best


# ---- planning ------------------------------------------------------------------------------------
def _limits_rad(cal: Calibration) -> tuple[np.ndarray, np.ndarray]:
    lims = np.radians([cal.joint_limits_deg(n) for n in ARM_JOINTS])
    return lims[:, 0], lims[:, 1]


def _ik_deg(xyz, cal: Calibration, yaw_deg: float, seed: np.ndarray | None, what: str, strict: bool) -> np.ndarray:
    """IK in degrees. ``strict``: straight top-down (the descent to the object); otherwise the approach is
    only a preference, because the SO-101 cannot point straight down above ~8 cm (wrist_flex limit)."""
    lo, hi = _limits_rad(cal)
    seeds = None if seed is None else np.vstack([np.radians(seed), np.zeros(5)])
    # a weak approach term converges slowly (the offset grasp point couples it to the position): more iterations
    kw = {} if strict else {"approach_weight": 0.002, "approach_tol": math.radians(75.0), "max_iter": 400}
    try:
        res = solve_ik(xyz, DOWN, math.radians(yaw_deg), lo, hi, seeds=seeds, tool_offset=GRASP_POINT, **kw)
    except UnreachableError as exc:
        raise UnreachableError(f"{what}: {exc}") from None
    return np.degrees(res.q)


def grasp_roll_deg(target_table, close_yaw_table_deg: float, height_m: float, base: BaseToTable,
                   cal: Calibration) -> float:
    """Wrist roll (deg) that closes the jaws along ``close_yaw_table_deg`` (table frame) at the grasp point."""
    p = base.table_to_base(target_table, height_m)
    lo, hi = cal.joint_limits_deg("wrist_roll")
    return roll_for_jaw_yaw(lambda r: np.radians(_ik_deg(p, cal, r, None, "grasp", strict=True)),
                            table_yaw_to_base(close_yaw_table_deg, base.yaw_deg), lo, hi)


def choose_grasp(rec: dict, target_table, frame_shape, table: TableCalibration, base: BaseToTable,
                 cal: Calibration, yaw_table_deg: float | None = None, roll_deg: float | None = None,
                 height_m: float | None = None, depth_m: np.ndarray | None = None, k: np.ndarray | None = None,
                 default_height: float = 0.015):
    """Jaw yaw and grasp height for one detection: the flags first, then the mask (and depth), else defaults."""
    notes: list[str] = []
    mask = record_mask(rec, frame_shape)
    if height_m is None and depth_m is not None and mask is not None:
        if k is None:
            raise ClonError("a depth image needs the camera intrinsics (--intrinsics FX FY CX CY)")
        height_m, top = grasp_height_from_depth(depth_m, mask, k, table.homography)
        notes.append(f"grasp height {height_m * 1000:.1f} mm from the mask's depth (object top {top * 1000:.1f} mm)")
    elif height_m is None:
        height_m = default_height
        notes.append(f"grasp height {height_m * 1000:.1f} mm (default: no depth{'' if mask is not None else ', no mask'})")
    if roll_deg is not None:
        return GraspChoice(None, float(roll_deg), float(height_m), notes + [f"wrist roll {roll_deg:g} deg (--yaw)"])
    if yaw_table_deg is None:
        if mask is None:
            notes.append("jaw yaw 0 deg (table x): the detection has no mask")
            yaw_table_deg = 0.0
        else:
            est = mask_grasp_axis(mask, table.homography)
            yaw_table_deg = est.close_yaw_deg
            notes.append(f"jaw yaw {yaw_table_deg:.1f} deg (table) across the mask's short side "
                         f"({est.short_m * 1000:.0f} x {est.long_m * 1000:.0f} mm)" if not est.ambiguous else
                         f"jaw yaw 0 deg (table x): the mask is about as long as wide "
                         f"({est.short_m * 1000:.0f} x {est.long_m * 1000:.0f} mm), no preferred axis")
    else:
        notes.append(f"jaw yaw {yaw_table_deg:g} deg (table, --grasp-yaw)")
    roll = grasp_roll_deg(target_table, yaw_table_deg, height_m, base, cal)
    return GraspChoice(float(yaw_table_deg), roll, float(height_m), notes)


def plan_pick(target_table, place_table, base: BaseToTable, cal: Calibration, cfg: PickConfig) -> PickPlan:
    """Waypoints of the whole pick-and-place; raises ``UnreachableError`` naming the unreachable step."""
    plan = PickPlan((float(target_table[0]), float(target_table[1])), (float(place_table[0]), float(place_table[1])))
    if cfg.grasp_height < 0 or cfg.place_height < 0:
        raise ClonError("grasp/place height must be >= 0 m above the table")
    wp = plan.waypoints
    home = np.asarray(cfg.home_xyz, float)
    q = _ik_deg(home, cal, cfg.yaw_deg, None, "home pose", strict=False)
    wp.append(Waypoint("home", q, cfg.gripper_open, home))

    def vertical(label, xy, z_from, z_to, gripper, strict=False):
        nonlocal q
        n = max(1, int(math.ceil(abs(z_to - z_from) / cfg.linear_step)))
        for k in range(1, n + 1):
            z = z_from + (z_to - z_from) * k / n
            p = base.table_to_base(xy, z)
            q = _ik_deg(p, cal, cfg.yaw_deg, q, f"{label} at table {np.round(xy, 3).tolist()} z={z:.3f} m", strict)
            wp.append(Waypoint(label, q, gripper, p))

    def above(label, xy, z, gripper, strict=False):
        nonlocal q
        p = base.table_to_base(xy, z)
        q = _ik_deg(p, cal, cfg.yaw_deg, q, f"{label} at table {np.round(xy, 3).tolist()}", strict)
        wp.append(Waypoint(label, q, gripper, p))

    t, pl = plan.target_table, plan.place_table
    z_above = cfg.grasp_height + cfg.approach_height
    above("above target", t, z_above, cfg.gripper_open, strict=True)
    vertical("descend", t, z_above, cfg.grasp_height, cfg.gripper_open, strict=True)
    wp.append(Waypoint("close", q, cfg.gripper_closed, wp[-1].xyz))
    vertical("lift", t, cfg.grasp_height, cfg.lift_height, cfg.gripper_closed)
    above("above place", pl, cfg.lift_height, cfg.gripper_closed)
    vertical("lower", pl, cfg.lift_height, cfg.place_height, cfg.gripper_closed)
    wp.append(Waypoint("open", q, cfg.gripper_open, wp[-1].xyz))
    vertical("retreat", pl, cfg.place_height, cfg.lift_height, cfg.gripper_open)
    wp.append(Waypoint("home", wp[0].joints_deg, cfg.gripper_open, home))
    return plan


def interpolate(waypoints: Sequence[Waypoint], cfg: PickConfig, start_deg: np.ndarray | None = None,
                start_gripper: float | None = None) -> list[Step]:
    """Linear joint-space steps between waypoints, none changing a joint by more than the caps."""
    steps: list[Step] = []
    prev_q = np.asarray(start_deg if start_deg is not None else waypoints[0].joints_deg, float)
    prev_g = float(start_gripper if start_gripper is not None else waypoints[0].gripper)
    for w in waypoints:
        dq = np.abs(w.joints_deg - prev_q).max()
        n = max(1, int(math.ceil(max(dq / cfg.max_step_deg, abs(w.gripper - prev_g) / cfg.max_gripper_step) - 1e-9)))
        for k in range(1, n + 1):
            a = k / n
            steps.append(Step(prev_q + a * (w.joints_deg - prev_q), prev_g + a * (w.gripper - prev_g), w.label))
        prev_q, prev_g = np.asarray(w.joints_deg, float), float(w.gripper)
    return steps


def goals_for(steps: Sequence[Step], cal: Calibration) -> list[dict[str, int]]:
    """Goal_Position ticks per step; any goal outside the calibration's limits raises (nothing is clipped)."""
    out = []
    for i, s in enumerate(steps):
        try:
            out.append(cal.goal_ticks(dict(zip(ARM_JOINTS, (float(v) for v in s.joints_deg))), s.gripper))
        except ClonError as exc:
            raise type(exc)(f"step {i + 1}/{len(steps)} ({s.label}): {exc}") from None
    return out


def format_trajectory(plan: PickPlan, steps: Sequence[Step], goals: Sequence[dict[str, int]]) -> str:
    head = ["step", "phase"] + [f"{n}[deg]" for n in ARM_JOINTS] + ["gripper[%]", "goal ticks"]
    lines = [
        f"target (table) = ({plan.target_table[0]:.4f}, {plan.target_table[1]:.4f}) m, "
        f"place (table) = ({plan.place_table[0]:.4f}, {plan.place_table[1]:.4f}) m, "
        f"{len(plan.waypoints)} waypoints, {len(steps)} steps",
        "  ".join(head),
    ]
    for i, (s, g) in enumerate(zip(steps, goals)):
        joints = "  ".join(f"{v:8.2f}" for v in s.joints_deg)
        ticks = ",".join(str(g[n]) for n in (*ARM_JOINTS, "gripper"))
        lines.append(f"{i + 1:4d}  {s.label:12s}  {joints}  {s.gripper:6.1f}  [{ticks}]")
    return "\n".join(lines)


def joints_from_bus(bus, cal: Calibration) -> tuple[np.ndarray, float]:
    pos = bus.sync_read("Present_Position")
    q = np.array([cal.to_degrees(n, pos[n]) for n in ARM_JOINTS])
    return q, cal.gripper_to_percent(pos["gripper"])


# ---- execution -----------------------------------------------------------------------------------
def execute(
    bus,
    cal: Calibration,
    goals: Sequence[dict[str, int]],
    cfg: PickConfig,
    labels: Sequence[str] | None = None,
    on_step: Callable[[int, str], None] | None = None,
    step_timeout_s: float | None = None,
    preflight_check: bool = True,
) -> None:
    """Send each goal, wait until reached; on ANY exception (Ctrl-C included) torque goes off first.

    Before a goal is sent it must lie in the calibrated range (``CalibrationRangeError`` otherwise: the
    servos' limit registers may be at factory values and would let it through) and within the step cap
    of the previous one. Serial faults arrive as ``PortLostError``; a Ctrl-C as ``MotionInterrupted``.
    """
    validate_config(cfg)  # the dataclass is mutable: check again what is about to be sent
    max_step_ticks = int(math.ceil(cfg.max_step_deg * MAX_TICK / 360.0)) + 2
    gripper_cap = int(cfg.max_gripper_step / 100 * MAX_TICK) + 2
    n_goals = len(goals)
    i = -1
    if getattr(bus, "calibration", None) is None:
        bus.calibration = cal  # the bus refuses every goal outside this calibration from now on
    try:
        for k, goal in enumerate(goals):  # refuse a bad plan before anything moves
            for n, v in goal.items():
                try:
                    cal.check_goal(n, v)
                except CalibrationRangeError as exc:
                    raise CalibrationRangeError(f"step {k + 1}/{n_goals}: {exc}") from None
        if preflight_check:
            preflight(bus, cal)  # too hot, wrong supply, a latched error, another arm's calibration: refuse
        names = list(bus.motors)
        if "gripper" in bus.motors:  # squeezing an object saturates at this torque instead of overloading
            bus.write("Torque_Limit", "gripper", cfg.gripper_torque_limit)
        bus.sync_write("Goal_Velocity", {n: cfg.velocity for n in names})
        bus.sync_write("Acceleration", {n: cfg.acceleration for n in names})
        last = dict(bus.enable_torque())  # holds the current pose: enabling torque never makes the arm jump
        for i, goal in enumerate(goals):
            for n, v in goal.items():
                cap = max_step_ticks if n != "gripper" else gripper_cap
                if abs(v - last[n]) > cap:
                    raise StepCapError(
                        f"step {i + 1}: {n} would move {abs(v - last[n])} ticks in one goal (cap {cap}); "
                        "the plan must start at the arm's current pose"
                    )
            bus.sync_write("Goal_Position", goal)
            _wait_reached(bus, goal, cfg, step_timeout_s, i, n_goals)
            last = dict(goal)
            if on_step is not None:
                on_step(i, labels[i] if labels else "")
    except BaseException as exc:
        where = f"step {i + 1}/{n_goals}" if i >= 0 else "before the first step"
        if isinstance(exc, PortLostError) and exc.unconfirmed is not None:
            # the bus already tried torque off on every motor it could reach, and its message says how it went
            raise PortLostError(f"motion stopped ({where}): {exc}", exc.unconfirmed) from None
        if isinstance(exc, BusError) and exc.unconfirmed is not None:  # a persistent motor fault, same
            err = type(exc)(f"motion stopped ({where}): {exc}")
            err.unconfirmed = exc.unconfirmed
            raise err from None
        unconfirmed = bus.torque_off_all()
        note = f"motion stopped ({where}); {torque_report(unconfirmed, bus.motors)}"
        if isinstance(exc, KeyboardInterrupt):
            raise MotionInterrupted(f"interrupted (Ctrl-C): {note}") from None
        if isinstance(exc, PortLostError):
            raise PortLostError(f"{exc}; {note}", unconfirmed) from None
        if isinstance(exc, ClonError):
            raise type(exc)(f"{exc}; {note}") from None
        if isinstance(exc, (OSError, termios.error)):  # a serial fault that got past the bus layer
            raise PortLostError(f"serial port failed: {exc!r}; {note}", unconfirmed) from None
        raise


def _wait_reached(bus, goal: dict[str, int], cfg: PickConfig, timeout_s: float | None, i: int, n: int) -> None:
    """Poll until every joint is within tolerance; the gripper also counts as done once it stalls
    (it closes on the object and stops short of its goal)."""
    deadline = time.monotonic() + (timeout_s if timeout_s is not None else 2.0 + 3.0 * 4095 / max(cfg.velocity, 1))
    last_g, last_move = None, time.monotonic()
    while True:
        check_load(bus.sync_read("Present_Load", list(goal)), cfg, bus, f"step {i + 1}/{n}")
        pos = bus.sync_read("Present_Position", list(goal))
        err = {k: abs(pos[k] - v) for k, v in goal.items()}
        now = time.monotonic()
        g_done = True
        if "gripper" in goal:
            if last_g is None or abs(pos["gripper"] - last_g) > 2:
                last_g, last_move = pos["gripper"], now
            g_done = err["gripper"] <= cfg.tolerance_ticks or now - last_move > 0.15
        if g_done and all(e <= cfg.tolerance_ticks for k, e in err.items() if k != "gripper"):
            return
        if now > deadline:
            worst = max(err, key=err.get)
            raise MotionError(
                f"step {i + 1}/{n}: {worst!r} is {err[worst]} ticks from its goal {goal[worst]} after the timeout "
                "(blocked, overloaded, or too slow a velocity cap)"
            )
        time.sleep(0.003)


def check_load(load: dict[str, int], cfg: PickConfig, bus, where: str) -> None:
    """``MotorOverloadError`` (after torque off on that motor) if a joint's |Present_Load| passes its limit."""
    for name, raw in load.items():
        pct = abs(raw) / 10.0  # Present_Load is in 0.1 % of the maximum torque
        limit = cfg.gripper_overload_pct if name == "gripper" else cfg.overload_pct
        if pct > limit:
            m = bus.motors[name]
            try:
                bus.write("Torque_Enable", name, 0)  # that motor first; execute then stops the others
            except BusError:
                pass
            raise MotorOverloadError(
                f"{where}: motor {name!r} (id {m.id}) load {pct:.1f} % > {limit:g} % (overload: blocked or "
                "carrying too much); its torque is off. Clear the obstruction, then `clon robot recover`"
            )


def gripper_position(joints_deg) -> np.ndarray:
    """Base-frame position (m) of the grasp point between the jaws (``GRASP_POINT``, what the plan puts on
    the object) for arm joint angles in degrees."""
    return tool_point(fk(np.radians(joints_deg)), GRASP_POINT)


__all__ = [
    "DetectionSource",
    "bundle_label",
    "NoDetectionError",
    "MotionError",
    "StepCapError",
    "PickConfigError",
    "MotionInterrupted",
    "validate_config",
    "PickConfig",
    "PickPlan",
    "plan_pick",
    "choose_grasp",
    "grasp_roll_deg",
    "interpolate",
    "goals_for",
    "execute",
    "locate_target",
    "box_centre_pixel",
    "format_trajectory",
    "joints_from_bus",
    "gripper_position",
]
