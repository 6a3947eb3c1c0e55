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
    JAW_CLEARANCE_M,
    GraspChoice,
    GraspMaskError,
    camera_pose_from_homography,
    descent_point,
    hold_point,
    extent_along,
    find_opening,
    container_centre,
    grasp_height_from_points,
    jaw_opening_for,
    mask_grasp_axis,
    mask_points_3d,
    narrowest_axis,
    plan_rim_grasp,
    record_mask,
    RIM_INSIDE_M,
    RIM_TILT_DEG,
    roll_for_jaw_heading,
    roll_for_jaw_yaw,
    table_yaw_to_base,
)
from clon.robot.pose_grasp import PoseGraspError, place_turn_deg, plan_pose_grasp, record_pose
from clon.robot.kinematics import (DOWN, GRASP_POINT, PAN_AXIS_XY, UnreachableError, fk, level_jaw_approach, solve_ik,
                                   tool_point)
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


PLACE_DROP_M = 0.004  # m the held object is released above its resting height (never pressed into the table)
# m above its standing height a rim-held object is let go: it hangs turned ~9-14 deg about the pinch (MuJoCo
# scene, the mug), so its far side, ~80 mm out, then meets the table; lower, the arm would push it over when the
# jaws open (the arm goes on to its goal once the object no longer holds it up)
PINCH_RELEASE_M = 0.012
LIFT_ABOVE_GRASP_M = 0.04  # m the grasp point rises at least: a tall object grasped high is still lifted clear
LIFT_LOWER_STEP_M = 0.005  # a tilted carry out of reach at that height goes this much lower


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
    "grasp_width": (0.0, 0.2, True),
    "jaw_clearance": (0.0, 0.03, True),
    "place_turn_deg": (-180.0, 180.0, True),
    "approach_tilt_deg": (0.0, 45.0, True),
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
    grasp_width: float = 0.0  # m, the object across the jaws; 0 = unknown: GRASP_POINT (a 40 mm object) goes on it
    jaw_clearance: float = JAW_CLEARANCE_M  # m between the fixed jaw and the object on the way down
    place_turn_deg: float = 0.0  # wrist roll added between grasp and place: turns the object about the vertical
    # the approach leans this far out in the arm's plane from the descent to the retreat, the jaw axis held level
    # on the ``jaw_turn`` side (+1/-1, ``kinematics.level_jaw_axes``), so a held object keeps its attitude;
    # 0: straight down to the object, the carry's approach only a preference
    approach_tilt_deg: float = 0.0
    jaw_turn: int = 0
    descent_offset: tuple[float, float, float] | None = None  # gripper-frame point on the grasp point (None: width)
    hold_offset: tuple[float, float, float] | None = None  # gripper-frame point on the held object's centre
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
    if cfg.jaw_turn not in ((-1, 1) if cfg.approach_tilt_deg > 0 else (-1, 0, 1)) or isinstance(cfg.jaw_turn, bool):
        raise PickConfigError("jaw_turn", f"jaw_turn = {cfg.jaw_turn!r}: expected -1 or +1 with a tilted approach "
                              f"(approach_tilt_deg {cfg.approach_tilt_deg:g}), else 0")
    for name in ("descent_offset", "hold_offset"):
        v = getattr(cfg, name)
        if v is not None and not _small_point(v):
            raise PickConfigError(name, f"{name} = {v!r} must be None or 3 finite numbers within 0.2 m (gripper frame)")


def _small_point(v) -> bool:
    """3 finite numbers (m) within 0.2 m of the gripper frame: a point on or between the jaws."""
    try:
        p = np.asarray(v, float).reshape(-1)
    except (TypeError, ValueError):
        return False
    return p.shape == (3,) and bool(np.isfinite(p).all()) and float(np.abs(p).max()) <= 0.2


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
                  min_score: float = 0.0, depth_mm: np.ndarray | None = None,
                  k: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The best-scoring detection named ``name`` -> its box centre on the table (m, table frame). With K (and
    depth, mm) the detector is asked for them too: the CLON runtime then adds each detection's 6D pose."""
    height, width = rgb.shape[:2]
    table.check_image_size(width, height)
    records = detect(rgb) if k is None else detect(rgb, depth_mm=depth_mm, K=k)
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


def _ik_deg(xyz, cal: Calibration, yaw_deg: float, seed: np.ndarray | None, what: str, strict: bool,
            offset: np.ndarray = GRASP_POINT, approach: np.ndarray = DOWN) -> np.ndarray:
    """IK in degrees. ``strict``: along ``approach`` (straight down: the descent to the object); otherwise the
    approach is only a preference, because the SO-101 cannot point straight down above ~8 cm (wrist_flex limit)."""
    lo, hi = _limits_rad(cal)
    seeds = None if seed is None else np.vstack([np.radians(seed), np.zeros(5)])
    # a weak approach term converges slowly (the offset grasp point couples it to the position): more iterations
    kw = {} if strict else {"approach_weight": 0.002, "approach_tol": math.radians(75.0), "max_iter": 400}
    try:
        res = solve_ik(xyz, approach, math.radians(yaw_deg), lo, hi, seeds=seeds, tool_offset=offset, **kw)
    except UnreachableError as exc:
        raise UnreachableError(f"{what}: {exc}") from None
    return np.degrees(res.q)


def grasp_roll_deg(target_table, close_yaw_table_deg: float, height_m: float, base: BaseToTable,
                   cal: Calibration, width_m: float = 0.0) -> float:
    """Wrist roll (deg) that closes the jaws along ``close_yaw_table_deg`` (table frame) at the grasp point."""
    p = base.table_to_base(target_table, height_m)
    lo, hi = cal.joint_limits_deg("wrist_roll")
    offset = _tool_points(width_m, JAW_CLEARANCE_M)[0]
    return roll_for_jaw_yaw(lambda r: np.radians(_ik_deg(p, cal, r, None, "grasp", strict=True, offset=offset)),
                            table_yaw_to_base(close_yaw_table_deg, base.yaw_deg), lo, hi)


def _tool_points(width_m: float, clearance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(descent, hold) gripper-frame points for an object ``width_m`` across the jaws; an unknown width (0)
    keeps ``GRASP_POINT`` for both."""
    if width_m <= 0.0:
        return GRASP_POINT, GRASP_POINT
    return descent_point(width_m, clearance_m), hold_point(width_m)


def choose_grasp(rec: dict, target_table, frame_shape, table: TableCalibration, base: BaseToTable,
                 cal: Calibration, yaw_table_deg: float | None = None, roll_deg: float | None = None,
                 height_m: float | None = None, depth_m: np.ndarray | None = None, k: np.ndarray | None = None,
                 default_height: float = 0.015, min_open: float = 70.0):
    """Jaw yaw and grasp height for one detection: the flags first, then the mask (and depth), else defaults.
    With depth the mask's points are back-projected: their table xy give the axes, the object's width across
    the jaws (so the fixed jaw clears it and the gripper opens wide enough) and the point to grasp; where they
    show an open container (``grasp.find_opening``) and no flag is given, its rim is pinched (``choose_rim_grasp``)."""
    notes: list[str] = []
    mask = record_mask(rec, frame_shape)
    pts = None
    if depth_m is not None and mask is not None:
        if k is None:
            raise ClonError("a depth image needs the camera intrinsics (--intrinsics FX FY CX CY)")
        pts = mask_points_3d(depth_m, mask, k, table.homography)
        rim = find_opening(pts) if yaw_table_deg is None and roll_deg is None and height_m is None else None
        if rim is not None:
            return choose_rim_grasp(rim, pts, base, cal, min_open=min_open)
    if height_m is None and pts is not None:
        height_m, top = grasp_height_from_points(pts[:, 2])
        notes.append(f"grasp height {height_m * 1000:.1f} mm from the mask's depth (object top {top * 1000:.1f} mm)")
    elif height_m is None:
        height_m = default_height
        notes.append(f"grasp height {height_m * 1000:.1f} mm (default: no depth{'' if mask is not None else ', no mask'})")
    if roll_deg is not None:
        return GraspChoice(None, float(roll_deg), float(height_m), notes + [f"wrist roll {roll_deg:g} deg (--yaw)"])
    if yaw_table_deg is None:
        yaw_table_deg = _mask_yaw(mask, pts, table, notes)
    else:
        notes.append(f"jaw yaw {yaw_table_deg:g} deg (table, --grasp-yaw)")
    width = centre = opening = None
    if pts is not None:
        width, centre = _width_and_centre(pts[:, :2], yaw_table_deg)
        opening = jaw_opening_for(width, min_open=min_open)
        notes.append(f"{width * 1000:.0f} mm across the jaws (mask depth): gripper open {opening:g} %, grasp at "
                     f"table ({centre[0]:.4f}, {centre[1]:.4f}) m")
        target_table = centre
    roll = grasp_roll_deg(target_table, yaw_table_deg, height_m, base, cal, width or 0.0)
    return GraspChoice(float(yaw_table_deg), roll, float(height_m), notes, width, centre, opening)


RIM_TILTS_DEG = (RIM_TILT_DEG, 25.0, 30.0)  # tried in turn: the least tilt that reaches the pinch and above it


def _rim_roll(p: np.ndarray, offset: np.ndarray, heading_deg: float, turn: int, tilt_deg: float, cal: Calibration,
              above_m: float) -> tuple[float, np.ndarray]:
    """(wrist roll deg, joints rad) putting the fixed jaw inside at the pinch ``p`` (base m) with the approach
    tilted ``tilt_deg``; ``UnreachableError`` unless the point ``above_m`` over it is reachable the same way too."""
    lo, hi = cal.joint_limits_deg("wrist_roll")
    approach = level_jaw_approach(p, offset[0], turn, tilt_deg)

    def solve(roll: float) -> np.ndarray:
        return np.radians(_ik_deg(p, cal, roll, None, "rim pinch", True, offset, approach))

    roll = roll_for_jaw_heading(solve, heading_deg, lo, hi)
    up = p + np.array([0.0, 0.0, above_m])
    _ik_deg(up, cal, roll, None, "above the rim pinch", True, offset, level_jaw_approach(up, offset[0], turn, tilt_deg))
    return roll, solve(roll)


def _held_offset(q_rad: np.ndarray, centre_base: np.ndarray) -> tuple[float, float, float]:
    """Gripper-frame point of an object's centre (base m) at the grasp pose ``q_rad``: what the carry puts on the
    place point. A rim-pinched mug is pressed where it stands (the MuJoCo scene: it does not slide at the close)."""
    t = fk(q_rad)
    h = t[:3, :3].T @ (np.asarray(centre_base, float) - t[:3, 3])
    return float(h[0]), float(h[1]), float(h[2])


def choose_rim_grasp(opening, pts: np.ndarray | None, base: BaseToTable, cal: Calibration, tilts_deg=RIM_TILTS_DEG,
                     min_open: float = 70.0, above_m: float = 0.04) -> GraspChoice:
    """A pinch across an open container's wall (``grasp.plan_rim_grasp``): the approach tilted out in the arm's
    plane (top-down, the SO-101 reaches ~8-9 cm at 0.17-0.26 m, under a mug's rim), the least of ``tilts_deg``
    that reaches the pinch and ``above_m`` over it; the jaw axis level across the wall and the wrist rolled so
    the fixed jaw goes inside the rim, the moving jaw outside. The carry places the centre of the points'
    footprint (``grasp.container_centre``, a handle taken in)."""
    axis = np.linalg.solve(base.matrix(), np.r_[PAN_AXIS_XY, 0.0, 1.0])[:2]  # the pan axis on the table
    rim = plan_rim_grasp(opening, axis, pts)
    p = base.table_to_base(rim.point, rim.height_m)
    a = math.radians(rim.inward_yaw_deg + base.yaw_deg)
    heading = np.array([math.cos(a), math.sin(a)])
    outward = p[:2] - PAN_AXIS_XY - (heading @ (p[:2] - PAN_AXIS_XY)) * heading
    turn = 1 if outward[0] * heading[1] - outward[1] * heading[0] > 0 else -1
    offset = np.asarray(rim.descent_offset)
    for i, tilt_deg in enumerate(tilts_deg):
        try:
            roll, q = _rim_roll(p, offset, math.degrees(a), turn, tilt_deg, cal, above_m)
            break
        except (UnreachableError, GraspMaskError):
            if i == len(tilts_deg) - 1:
                raise
    centre = container_centre(opening, pts)
    hold = _held_offset(q, base.table_to_base(centre, rim.height_m))
    gripper = jaw_opening_for(rim.wall_m + RIM_INSIDE_M + JAW_CLEARANCE_M, min_open=min_open)
    notes = [f"an opening in the mask's depth: rim {opening.outer_m * 2000:.0f} mm across at {opening.top_m * 1000:.0f} "
             f"mm, wall read as {opening.wall_m * 1000:.0f} mm; rim pinch at table ({rim.point[0]:.4f}, "
             f"{rim.point[1]:.4f}) m, pads at {rim.height_m * 1000:.0f} mm, fixed jaw inside (heading "
             f"{rim.inward_yaw_deg:.1f} deg, table), approach tilted {tilt_deg:g} deg out, wrist roll {roll:.1f} deg, "
             f"gripper open {gripper:g} %; places the footprint's centre table ({centre[0]:.4f}, {centre[1]:.4f}) m"]
    return GraspChoice(rim.inward_yaw_deg, roll, rim.height_m, notes, rim.wall_m, rim.point, gripper, 0.0, tilt_deg,
                       turn, rim.descent_offset, hold)


def apply_grasp(cfg: PickConfig, grasp: GraspChoice) -> None:
    """A grasp choice into the pick's settings (height, roll, width, opening, place turn), then checked."""
    cfg.grasp_height, cfg.yaw_deg = grasp.height_m, grasp.roll_deg
    cfg.grasp_width = grasp.width_m or 0.0
    cfg.place_turn_deg = grasp.place_turn_deg
    cfg.approach_tilt_deg, cfg.jaw_turn = grasp.tilt_deg, grasp.jaw_turn
    cfg.descent_offset, cfg.hold_offset = grasp.descent_offset, grasp.hold_offset
    if grasp.gripper_open is not None:
        cfg.gripper_open = max(cfg.gripper_open, grasp.gripper_open)
    validate_config(cfg)


GRASP_SOURCES = ("auto", "pose", "mask")  # auto: the pose when the detection has one, else the mask


def choose_pose_grasp(pose: tuple[np.ndarray, np.ndarray], points_mm: np.ndarray, table: TableCalibration,
                      k: np.ndarray, base: BaseToTable, cal: Calibration, target_yaw_deg: float | None = None,
                      min_open: float = 70.0, source: str = "pose") -> GraspChoice:
    """The grasp planned in the object's frame (``pose_grasp.plan_pose_grasp``) from a model -> camera pose
    (R, t mm), the model's points (mm) and the camera's table pose from the homography and K; with
    ``target_yaw_deg`` the wrist turns on the way so the object stands at that table yaw."""
    cam_R, cam_t = camera_pose_from_homography(table.homography, k)
    g = plan_pose_grasp(pose[0], pose[1], points_mm, cam_R, cam_t)
    opening = jaw_opening_for(g.width_m, min_open=min_open)
    notes = [f"grasp from the {source}: jaw yaw {g.close_yaw_deg:.1f} deg (table) across the narrowest side "
             f"({g.width_m * 1000:.0f} x {g.length_m * 1000:.0f} mm), height {g.height_m * 1000:.1f} mm (top seen from "
             f"above {g.seen_top_m * 1000:.1f} mm, highest point {g.top_m * 1000:.1f} mm), gripper open {opening:g} %, at table ({g.centre_table[0]:.4f}, "
             f"{g.centre_table[1]:.4f}) m"]
    turn = 0.0
    if target_yaw_deg is not None:
        turn = place_turn_deg(g.object_yaw_deg, target_yaw_deg)
        notes.append(f"object yaw {g.object_yaw_deg:.1f} deg -> placed at {target_yaw_deg:g} deg: wrist turn {turn:.1f} deg")
    roll = grasp_roll_deg(g.centre_table, g.close_yaw_deg, g.height_m, base, cal, g.width_m)
    return GraspChoice(g.close_yaw_deg, roll, g.height_m, notes, g.width_m, g.centre_table, opening, turn)


def pick_grasp(mode: str, rec: dict, points_mm: np.ndarray | None, target_table, frame_shape,
               table: TableCalibration, base: BaseToTable, cal: Calibration, depth_m=None, k=None,
               target_yaw_deg: float | None = None, **mask_kw) -> GraspChoice:
    """``mode`` pose / mask / auto (``GRASP_SOURCES``): the pose grasp needs the record's pose, the model's
    points and K; the mask grasp takes ``choose_grasp``'s flags in ``mask_kw``. auto falls back to the mask
    when the pose grasp refuses the pose (below the table, not a rotation), saying so in the grasp's notes."""
    if mode not in GRASP_SOURCES:
        raise ClonError(f"--grasp {mode!r}: expected one of {', '.join(GRASP_SOURCES)}")
    pose = record_pose(rec)
    if mode == "pose" and (pose is None or points_mm is None or k is None):
        missing = "pose" if pose is None else "model points" if points_mm is None else "camera intrinsics"
        raise GraspMaskError(f"--grasp pose: the detection of {rec.get('name')!r} comes without {missing}")
    refused = None
    if mode != "mask" and pose is not None and points_mm is not None and k is not None:
        source = str((rec.get("pose") or {}).get("source") or "pose")
        try:
            return choose_pose_grasp(pose, points_mm, table, k, base, cal, target_yaw_deg, source=f"pose ({source})")
        except PoseGraspError as exc:
            if mode == "pose":
                raise
            refused = f"pose grasp refused ({exc}): grasp from the mask instead"
    choice = choose_grasp(rec, target_table, frame_shape, table, base, cal, depth_m=depth_m, k=k, **mask_kw)
    if refused:
        choice.notes.insert(0, refused)
    return choice


def _mask_yaw(mask, pts, table: TableCalibration, notes: list[str]) -> float:
    """The jaw yaw across the mask's short side (from its depth points when there are some)."""
    if mask is None:
        notes.append("jaw yaw 0 deg (table x): the detection has no mask")
        return 0.0
    if pts is not None:
        yaw, short, long_ = narrowest_axis(pts[:, :2])
        notes.append(f"jaw yaw {yaw:.1f} deg (table) across the mask's narrowest side ({short * 1000:.0f} x "
                     f"{long_ * 1000:.0f} mm, from its depth points)")
        return yaw
    est = mask_grasp_axis(mask, table.homography)
    if est.ambiguous:
        notes.append(f"jaw yaw 0 deg (table x): the mask is about as long as wide "
                     f"({est.short_m * 1000:.0f} x {est.long_m * 1000:.0f} mm), no preferred axis")
    else:
        notes.append(f"jaw yaw {est.close_yaw_deg:.1f} deg (table) across the mask's short side "
                     f"({est.short_m * 1000:.0f} x {est.long_m * 1000:.0f} mm)")
    return est.close_yaw_deg


def _width_and_centre(points_xy: np.ndarray, close_yaw_deg: float) -> tuple[float, tuple[float, float]]:
    """The points' extent along the closing direction, and the point to grasp: the middle of that extent, and
    along the jaws the median point."""
    width, mid_u = extent_along(points_xy, close_yaw_deg)
    a = math.radians(close_yaw_deg)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    mid_v = float(np.median(np.asarray(points_xy, float) @ v))  # along the jaws: where the bulk is
    c = mid_u * u + mid_v * v
    return width, (float(c[0]), float(c[1]))


def _plan_tool_points(cfg: PickConfig) -> tuple[np.ndarray, np.ndarray]:
    """(descent, hold) gripper-frame points: the grasp's own (``descent_offset``, ``hold_offset``) where it set
    them, else from ``grasp_width``."""
    down_pt, hold_pt = _tool_points(cfg.grasp_width, cfg.jaw_clearance)
    if cfg.descent_offset is not None:
        down_pt = np.asarray(cfg.descent_offset, float)
    if cfg.hold_offset is not None:
        hold_pt = np.asarray(cfg.hold_offset, float)
    return down_pt, hold_pt


def plan_pick(target_table, place_table, base: BaseToTable, cal: Calibration, cfg: PickConfig) -> PickPlan:
    """Waypoints of the whole pick-and-place; raises ``UnreachableError`` naming the unreachable step. With a
    known ``grasp_width`` the descent puts the fixed jaw ``jaw_clearance`` beside the object and the carry
    puts the held object's centre (against the fixed jaw) on the place point; ``place_turn_deg`` turns it.
    With ``approach_tilt_deg`` every pose from the descent to the retreat is solved strictly along the tilted
    approach at the same wrist roll, so a held object keeps its attitude (only turning about the vertical); the
    carry then goes as high as that reaches, ``LIFT_ABOVE_GRASP_M`` over the grasp or 5 mm less."""
    z_lift = max(cfg.lift_height, cfg.grasp_height + LIFT_ABOVE_GRASP_M)
    if cfg.approach_tilt_deg <= 0.0:
        return _plan_at(target_table, place_table, base, cal, cfg, z_lift)
    try:
        return _plan_at(target_table, place_table, base, cal, cfg, z_lift)
    except UnreachableError:
        return _plan_at(target_table, place_table, base, cal, cfg, z_lift - LIFT_LOWER_STEP_M)


def _plan_at(target_table, place_table, base: BaseToTable, cal: Calibration, cfg: PickConfig, z_lift: float) -> PickPlan:
    """``plan_pick``'s waypoints with the carry at ``z_lift`` (m above the table)."""
    plan = PickPlan((float(target_table[0]), float(target_table[1])), (float(place_table[0]), float(place_table[1])))
    if cfg.grasp_height < 0 or cfg.place_height < 0:
        raise ClonError("grasp/place height must be >= 0 m above the table")
    wp = plan.waypoints
    down_pt, hold_pt = _plan_tool_points(cfg)
    tilted = cfg.approach_tilt_deg > 0.0
    home = np.asarray(cfg.home_xyz, float)
    q = _ik_deg(home, cal, cfg.yaw_deg, None, "home pose", strict=False)
    wp.append(Waypoint("home", q, cfg.gripper_open, home))

    def move(label, xy, z_from, z_to, gripper, strict=tilted, offset=down_pt, yaw=cfg.yaw_deg):
        nonlocal q  # z_from None: one pose at z_to; else straight vertical, one IK solution per linear_step
        n = 1 if z_from is None else max(1, int(math.ceil(abs(z_to - z_from) / cfg.linear_step)))
        for k in range(1, n + 1):
            z = z_to if z_from is None else z_from + (z_to - z_from) * k / n
            p = base.table_to_base(xy, z)
            where = f"{label} at table {np.round(xy, 3).tolist()}" + ("" if z_from is None else f" z={z:.3f} m")
            approach = level_jaw_approach(p, offset[0], cfg.jaw_turn, cfg.approach_tilt_deg) if tilted else DOWN
            q = _ik_deg(p, cal, yaw, q, where, strict, offset, approach)
            wp.append(Waypoint(label, q, gripper, p))

    t, pl = plan.target_table, plan.place_table
    z_above = cfg.grasp_height + cfg.approach_height
    turned = cfg.yaw_deg + cfg.place_turn_deg
    # the object hangs from the jaws as it was grasped: release it just above where it stands on the table
    z_place = max(cfg.place_height, cfg.grasp_height + PLACE_DROP_M)
    if tilted:  # held at one side (a rim) it hangs turned about the pinch, its far side low: open as that lands
        z_place = cfg.grasp_height + PINCH_RELEASE_M
    move("above target", t, None, z_above, cfg.gripper_open, strict=True)
    move("descend", t, z_above, cfg.grasp_height, cfg.gripper_open, strict=True)
    wp.append(Waypoint("close", q, cfg.gripper_closed, wp[-1].xyz))
    move("lift", t, cfg.grasp_height, z_lift, cfg.gripper_closed)
    move("above place", pl, None, z_lift, cfg.gripper_closed, offset=hold_pt, yaw=turned)
    move("lower", pl, z_lift, z_place, cfg.gripper_closed, offset=hold_pt, yaw=turned)
    wp.append(Waypoint("open", q, cfg.gripper_open, wp[-1].xyz))
    move("retreat", pl, z_place, z_lift, cfg.gripper_open, offset=hold_pt, yaw=turned)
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
    clock: Callable[[], float] = time.monotonic,
) -> None:
    """Send each goal, wait until reached; on ANY exception (Ctrl-C included) torque goes off first.

    Before a goal is sent it must lie in the calibrated range (``CalibrationRangeError`` otherwise: the
    servos' limit registers may be at factory values and would let it through) and within the step cap
    of the previous one. Serial faults arrive as ``PortLostError``; a Ctrl-C as ``MotionInterrupted``.
    ``clock``: the arm's time in seconds, which the timeouts and the gripper's stall are measured in (a
    simulator's own time: a simulated arm moves only as fast as the simulation runs, not with the wall clock).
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
            _wait_reached(bus, goal, cfg, step_timeout_s, i, n_goals, clock,
                          contact=bool(labels) and labels[i] in CONTACT_PHASES)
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


# Setting the held object down: it may have slid down in the jaws on the lift, so it meets the table before the
# arm reaches the release height. In these phases an arm stopped short of its goal (every joint still for
# ``CONTACT_STILL_POLLS`` polls, within ``CONTACT_TICKS``) has put the object on the table: the goal
# counts as reached and the jaws open there (lower until contact) instead of pressing it into the table, where
# the shoulder and elbow stall on the jaws' grip and the goal is never reached; the arm holds that pose while
# the jaws open.
CONTACT_PHASES = ("lower", "open")
# A joint pressing the object into the table builds load with its error (32 N m/rad of 3.35 N m: the 70 %
# overload at ~45 ticks): the stop must come well before that, and beyond the 25-tick reach tolerance.
CONTACT_TICKS = 60  # about 5 deg of a joint: more is a blocked arm, not an object resting on the table
CONTACT_STILL_POLLS = 10  # polls (two status reads each) without a joint moving more than 2 ticks
CONTACT_STILL_S = 0.05


def _wait_reached(bus, goal: dict[str, int], cfg: PickConfig, timeout_s: float | None, i: int, n: int,
                  clock: Callable[[], float] = time.monotonic, contact: bool = False) -> None:
    """Poll until every joint is within tolerance; the gripper also counts as done once it stalls
    (it closes on the object and stops short of its goal); with ``contact`` the arm too (``CONTACT_PHASES``)."""
    deadline = clock() + (timeout_s if timeout_s is not None else 2.0 + 3.0 * 4095 / max(cfg.velocity, 1))
    last_g, last_move = None, clock()
    still = _Stillness()
    while True:
        check_load(bus.sync_read("Present_Load", list(goal)), cfg, bus, f"step {i + 1}/{n}")
        pos = bus.sync_read("Present_Position", list(goal))
        err = {k: abs(pos[k] - v) for k, v in goal.items()}
        now = clock()
        g_done = True
        if "gripper" in goal:
            if last_g is None or abs(pos["gripper"] - last_g) > 2:
                last_g, last_move = pos["gripper"], now
            g_done = err["gripper"] <= cfg.tolerance_ticks or now - last_move > 0.15
        if g_done and all(e <= cfg.tolerance_ticks for k, e in err.items() if k != "gripper"):
            return
        if contact and g_done and still(pos, now) and all(e <= CONTACT_TICKS for k, e in err.items() if k != "gripper"):
            return
        if now > deadline:
            worst = max(err, key=err.get)
            raise MotionError(
                f"step {i + 1}/{n}: {worst!r} is {err[worst]} ticks from its goal {goal[worst]} after the timeout "
                "(blocked, overloaded, or too slow a velocity cap)"
            )
        time.sleep(0.003)


class _Stillness:
    """Whether the arm joints have not moved (<= 2 ticks a poll) for ``CONTACT_STILL_POLLS`` polls and
    ``CONTACT_STILL_S``."""

    def __init__(self) -> None:
        self.last: dict[str, int] | None = None
        self.polls, self.since = 0, 0.0

    def __call__(self, pos: dict[str, int], now: float) -> bool:
        arm = {k: v for k, v in pos.items() if k != "gripper"}
        if self.last is None or any(abs(v - self.last[k]) > 2 for k, v in arm.items()):
            self.polls, self.since = 0, now
        else:
            self.polls += 1
        self.last = arm
        return self.polls >= CONTACT_STILL_POLLS and now - self.since >= CONTACT_STILL_S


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
    "choose_pose_grasp",
    "choose_rim_grasp",
    "pick_grasp",
    "apply_grasp",
    "GRASP_SOURCES",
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
