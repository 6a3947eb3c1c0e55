"""A grasp from a detection mask: jaw yaw from the mask's principal axis, grasp height from depth.

The mask's pixels are mapped to the table plane with the table homography and their second moments give
the object's long axis; the jaws must close across the narrow side, i.e. along the short axis. A mask
whose two axes are about as long as each other (a square, a disc) has no preferred yaw: that is reported
(``ambiguous``) and the short axis is then fixed to the table's x axis, deterministically.

With a depth image (z-depth along the optical axis in metres, as a RealSense or MuJoCo's depth buffer
gives it) and the camera intrinsics K, the camera pose relative to the table follows from the homography
(H_table_to_pixel ~ K [r1 r2 t], Zhang 2000, "A flexible new technique for camera calibration"); the mask's
pixels are back-projected to the table frame and the object's top height is a high percentile of their z.

The jaw closing direction is the gripper frame's x axis: the moving jaw's hinge (joint ``gripper`` of
``so101_new_calib.xml``) lies along the gripperframe site's -y, with the approach along its z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clon.artifacts.bop_results import rle_to_mask
from clon.errors import ClonError
from clon.robot.kinematics import ROLL_AXIS_X_M, UnreachableError, fk

JAW_AXIS = 0  # gripper frame x: the direction the jaws close along (see the module docstring)
AMBIGUOUS_RATIO = 1.15  # long/short axis length ratio under which a mask gives no preferred yaw


class GraspMaskError(ClonError):
    pass


class DepthError(ClonError):
    pass


@dataclass(frozen=True)
class AxisEstimate:
    close_yaw_deg: float  # table frame, direction the jaws close along (the short axis), in (-90, 90]
    long_m: float  # object extent along the long axis (4 sigma of the mask points)
    short_m: float
    ambiguous: bool  # axes about as long as each other: close_yaw_deg is the default 0

    @property
    def ratio(self) -> float:
        return self.long_m / max(self.short_m, 1e-12)


def _wrap(deg: float, period: float) -> float:
    d = math.fmod(float(deg), period)
    if d <= -period / 2:
        d += period
    elif d > period / 2:
        d -= period
    return d


def wrap_half_turn(deg: float) -> float:
    """An undirected axis angle -> (-90, 90] degrees (a jaw pair is symmetric under 180 deg)."""
    return _wrap(deg, 180.0)


def principal_axes(points_xy: np.ndarray, ambiguous_ratio: float = AMBIGUOUS_RATIO) -> AxisEstimate:
    """Second moments of table-frame points -> the short axis's yaw (the jaw closing direction)."""
    p = np.asarray(points_xy, float).reshape(-1, 2)
    if len(p) < 5:
        raise GraspMaskError(f"the mask has {len(p)} pixels: too few for a grasp axis (need >= 5)")
    cov = np.cov((p - p.mean(axis=0)).T)
    vals, vecs = np.linalg.eigh(cov)  # ascending: vecs[:, 0] is the short axis
    short, long_ = (4.0 * math.sqrt(max(v, 0.0)) for v in vals)
    if long_ < ambiguous_ratio * short:
        return AxisEstimate(0.0, long_, short, True)
    yaw = math.degrees(math.atan2(vecs[1, 0], vecs[0, 0]))
    return AxisEstimate(wrap_half_turn(yaw), long_, short, False)


def mask_points_table(mask: np.ndarray, pixel_to_table: np.ndarray) -> np.ndarray:
    """Pixel centres of a bool mask -> table-plane points (m) through the pixel -> table homography."""
    rows, cols = np.nonzero(np.asarray(mask, bool))
    uv1 = np.c_[cols.astype(float), rows.astype(float), np.ones(len(rows))]
    h = uv1 @ np.asarray(pixel_to_table, float).T
    return h[:, :2] / h[:, 2:3]


def mask_grasp_axis(mask: np.ndarray, pixel_to_table: np.ndarray) -> AxisEstimate:
    """Detection mask (H x W bool) -> the jaw closing yaw in the table frame."""
    return principal_axes(mask_points_table(mask, pixel_to_table))


def camera_pose_from_homography(pixel_to_table: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_cam = R X_table + t, from the table homography and K (the table in front of the camera)."""
    h = np.linalg.inv(np.asarray(k, float)) @ np.linalg.inv(np.asarray(pixel_to_table, float))
    scale = 2.0 / (np.linalg.norm(h[:, 0]) + np.linalg.norm(h[:, 1]))
    if h[2, 2] * scale < 0:  # the table origin must lie in front of the camera (positive depth)
        scale = -scale
    r1, r2, t = h[:, 0] * scale, h[:, 1] * scale, h[:, 2] * scale
    r = np.c_[r1, r2, np.cross(r1, r2)]
    u, _, vt = np.linalg.svd(r)  # nearest rotation
    r = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    return r, t


def backproject_heights(depth_m: np.ndarray, mask: np.ndarray, k: np.ndarray, pixel_to_table: np.ndarray) -> np.ndarray:
    """Heights above the table (m) of the mask's pixels with a valid depth."""
    return mask_points_3d(depth_m, mask, k, pixel_to_table)[:, 2]


def grasp_height_from_depth(depth_m: np.ndarray, mask: np.ndarray, k: np.ndarray, pixel_to_table: np.ndarray,
                            fraction: float = 0.5, floor_m: float = 0.005, top_percentile: float = 90.0
                            ) -> tuple[float, float]:
    """(grasp height, object top height) in m above the table: the jaws close ``fraction`` of the way up."""
    return grasp_height_from_points(backproject_heights(depth_m, mask, k, pixel_to_table), fraction, floor_m,
                                    top_percentile)


def grasp_height_from_points(heights: np.ndarray, fraction: float = 0.5, floor_m: float = 0.005,
                             top_percentile: float = 90.0) -> tuple[float, float]:
    """(grasp height, object top) from the heights (m) of the object's visible points."""
    top = float(np.percentile(heights, top_percentile))
    if top <= 0.0:
        raise DepthError(f"the mask's top is {top * 1000:.1f} mm above the table: depth or table calibration wrong")
    return max(floor_m, fraction * top), top


def jaw_yaw_base(q_rad) -> float:
    """Base-frame yaw (deg, undirected) of the jaw closing axis for arm joints in radians."""
    axis = fk(q_rad)[:3, JAW_AXIS]
    return wrap_half_turn(math.degrees(math.atan2(axis[1], axis[0])))


def table_yaw_to_base(yaw_table_deg: float, base_yaw_deg: float) -> float:
    """A table-frame axis angle -> the base frame (p_base = Rz(base yaw) p_table)."""
    return wrap_half_turn(yaw_table_deg + base_yaw_deg)


def roll_for_jaw_yaw(solve, want_base_deg: float, roll_lo_deg: float, roll_hi_deg: float,
                     iterations: int = 3) -> float:
    """Wrist roll (deg) whose top-down IK pose ``solve(roll_deg) -> q_rad`` closes the jaws along
    ``want_base_deg``. Rolling turns the jaws about the (vertical) approach axis, so the error in jaw yaw
    is corrected by the roll directly; of the two rolls 180 deg apart the one nearest the range centre is
    kept, and a roll outside the calibrated range raises ``GraspMaskError``."""
    roll = 0.0
    for _ in range(iterations):
        err = wrap_half_turn(want_base_deg - jaw_yaw_base(solve(roll)))
        if abs(err) < 0.05:
            break
        # the gripper frame's z is the roll axis flipped (URDF gripper frame rpy (0, pi, 0)): approach down
        # means the roll axis points up, so +roll turns the jaws counter-clockwise seen from above
        roll += err
        centre = 0.5 * (roll_lo_deg + roll_hi_deg)
        roll = min((roll - 180.0, roll, roll + 180.0), key=lambda r: abs(r - centre))
        if not roll_lo_deg <= roll <= roll_hi_deg:
            raise GraspMaskError(f"jaw yaw {want_base_deg:.1f} deg (base) needs wrist roll {roll:.1f} deg, outside "
                                 f"the calibrated [{roll_lo_deg:.1f}, {roll_hi_deg:.1f}]")
    return roll


def record_mask(rec: dict, shape: tuple[int, int]) -> np.ndarray | None:
    """A detection record's mask (``segmentation`` COCO RLE, as ``to_records(with_masks=True)`` gives it,
    or a ``mask`` array), or None when the detector sent only a box."""
    if rec.get("mask") is not None:
        m = np.asarray(rec["mask"], bool)
    elif rec.get("segmentation") is not None:
        m = rle_to_mask(rec["segmentation"])
    else:
        return None
    if m.shape != tuple(shape):
        raise GraspMaskError(f"the detection mask is {m.shape[1]}x{m.shape[0]} px, the frame {shape[1]}x{shape[0]}")
    return m


@dataclass
class GraspChoice:
    close_yaw_table_deg: float | None  # None: the raw --yaw wrist roll was used
    roll_deg: float
    height_m: float
    notes: list[str]
    width_m: float | None = None  # object extent across the jaws (m), when the mask's depth or a pose gave it
    centre_table: tuple[float, float] | None = None  # table point (m) to grasp, when better than the box centre
    gripper_open: float | None = None  # % opening that passes ``width_m`` (``jaw_opening_for``)
    place_turn_deg: float = 0.0  # wrist turn between grasp and place (a target yaw of the placed object)
    tilt_deg: float = 0.0  # the approach's lean out in the arm's plane (``kinematics.level_jaw_approach``), 0: down
    jaw_turn: int = 0  # with a tilt: the level jaw axis's side of the arm (``kinematics.level_jaw_axes``)
    descent_offset: tuple[float, float, float] | None = None  # gripper-frame point on ``centre_table``
    hold_offset: tuple[float, float, float] | None = None  # gripper-frame point on the object's centre, held


# ---- the jaws' opening (so101_new_calib.xml) -----------------------------------------------------
# The fixed jaw's pad (box ``fixed_jaw_pad``) has its inner face 6.4 mm from the gripper frame along -x (the
# closing axis); the moving pad's inner face, at each gripper command (% of the joint range), lies this far
# beyond it along the closing axis (measured on the MJCF's ``moving_jaw_pad`` box: 79 mm at 70 %, 91 mm at
# 100 %). A one-sided gripper: the fixed jaw must come down beside the object, the moving one pushes it home.
FIXED_JAW_FACE_M = 0.0064
JAW_GAP_M = ((70.0, 0.0790), (80.0, 0.0853), (90.0, 0.0893), (100.0, 0.0908))
JAW_CLEARANCE_M = 0.004  # m left between each jaw and the object on the way down


def jaw_opening_for(width_m: float, clearance_m: float = JAW_CLEARANCE_M, min_open: float = 70.0) -> float:
    """The least gripper opening (%, at least ``min_open``) whose jaws pass ``width_m`` with ``clearance_m``
    on both sides; ``GraspMaskError`` naming both widths when even a fully open gripper is too narrow."""
    need = float(width_m) + 2.0 * clearance_m
    for pct, gap in JAW_GAP_M:
        if pct >= min_open and gap >= need:
            return pct
    if min_open > JAW_GAP_M[-1][0] and JAW_GAP_M[-1][1] >= need:
        return min_open
    raise GraspMaskError(f"the object is {width_m * 1000:.0f} mm across its narrowest side: the SO-101's jaws open "
                         f"{JAW_GAP_M[-1][1] * 1000:.0f} mm at most, less {clearance_m * 1000:.0f} mm clearance on "
                         "each side")


def descent_point(width_m: float, clearance_m: float = JAW_CLEARANCE_M) -> np.ndarray:
    """The gripper-frame point put on the object's centre on the way down: the fixed jaw ``clearance_m``
    outside the object's near side."""
    return np.array([-(FIXED_JAW_FACE_M + clearance_m + width_m / 2.0), 0.0, -0.0009])


def hold_point(width_m: float) -> np.ndarray:
    """Where the object's centre sits in the gripper frame once the moving jaw has pushed it onto the fixed one."""
    return np.array([-(FIXED_JAW_FACE_M + width_m / 2.0), 0.0, -0.0009])


def mask_points_3d(depth_m: np.ndarray, mask: np.ndarray, k: np.ndarray, pixel_to_table: np.ndarray) -> np.ndarray:
    """Table-frame points (m) of the mask's pixels with a valid depth: the object's visible surface, free of
    the parallax a homography alone gives a tall object's top."""
    depth = np.asarray(depth_m, float)
    m = np.asarray(mask, bool)
    if depth.shape != m.shape:
        raise DepthError(f"depth image is {depth.shape[1]}x{depth.shape[0]} px, the mask {m.shape[1]}x{m.shape[0]}")
    rows, cols = np.nonzero(m & np.isfinite(depth) & (depth > 0))
    if len(rows) < 5:
        raise DepthError(f"only {len(rows)} mask pixels have a valid depth (need >= 5)")
    rays = np.c_[cols.astype(float), rows.astype(float), np.ones(len(rows))] @ np.linalg.inv(np.asarray(k, float)).T
    r, t = camera_pose_from_homography(pixel_to_table, k)
    return (rays * depth[rows, cols][:, None] - t) @ r  # R^T (X - t), row-wise


def extent_along(points_xy: np.ndarray, yaw_deg: float, trim: float = 1.0) -> tuple[float, float]:
    """(width, middle) of table points along the direction ``yaw_deg``: the ``trim``-th to (100 - trim)-th
    percentile span, so a few depth-edge pixels do not widen the object."""
    a = math.radians(yaw_deg)
    s = np.asarray(points_xy, float).reshape(-1, 2) @ np.array([math.cos(a), math.sin(a)])
    lo, hi = np.percentile(s, [trim, 100.0 - trim])
    return float(hi - lo), float(0.5 * (lo + hi))


def narrowest_axis(points_xy: np.ndarray, trim: float = 1.0, step_deg: float = 2.0) -> tuple[float, float, float]:
    """(yaw deg in (-90, 90], width, length) of the horizontal direction along which the points are thinnest,
    each extent the ``trim``-th to (100 - trim)-th percentile span: unlike the second moments, this finds the
    side of a square or of a box turned diagonally to the jaws."""
    p = np.asarray(points_xy, float).reshape(-1, 2)
    if len(p) < 5:
        raise GraspMaskError(f"the mask has {len(p)} points: too few for a grasp axis (need >= 5)")
    a = np.radians(np.arange(0.0, 180.0, step_deg))
    s = p @ np.stack([np.cos(a), np.sin(a)])
    lo, hi = np.percentile(s, [trim, 100.0 - trim], axis=0)
    i = int(np.argmin(hi - lo))
    j = (i + len(a) // 2) % len(a)
    return wrap_half_turn(math.degrees(a[i])), float(hi[i] - lo[i]), float(hi[j] - lo[j])


# ---- a container's rim (a mug): one jaw inside the opening, one outside, closing across the wall ------------
RIM_BAND_M = 0.005  # points this close under the top are the rim
RIM_PINCH_DEPTH_M = 0.012  # the pads' centre this far under the rim's top (the pads are 14.4 mm tall)
OPENING_MAX_RATIO = 0.5  # an opening: the rim's inside lies under this fraction of the top


@dataclass(frozen=True)
class Opening:
    centre: tuple[float, float]  # table m, the rim circle's centre
    outer_m: float  # the rim's outer radius
    wall_m: float  # the wall's thickness at the rim
    top_m: float  # the rim's height above the table


def fit_circle(points_xy: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, radius) of the least-squares circle through table points (Kasa's algebraic fit)."""
    p = np.asarray(points_xy, float).reshape(-1, 2)
    a = np.c_[2.0 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(a, (p**2).sum(1), rcond=None)[0]
    return sol[:2], float(math.sqrt(max(sol[2] + sol[:2] @ sol[:2], 0.0)))


def find_opening(points: np.ndarray, top_percentile: float = 90.0) -> Opening | None:
    """The rim of an open container from its visible surface points (table frame, m): the points near the top
    lie on a thin ring and the inside of the ring is deep (under ``OPENING_MAX_RATIO`` of the top); None for any
    other shape (a flat top fills its circle, a duck's or a teddy's top is not a ring)."""
    p = np.asarray(points, float).reshape(-1, 3)
    if len(p) < 20:
        return None
    top = float(np.percentile(p[:, 2], top_percentile))
    ring = p[p[:, 2] >= top - RIM_BAND_M]
    if top <= 0.0 or len(ring) < 12:
        return None
    c, r = fit_circle(ring[:, :2])
    d = np.linalg.norm(ring[:, :2] - c, axis=1)
    inner, outer = (float(v) for v in np.percentile(d, [5.0, 99.0]))
    inside = p[np.linalg.norm(p[:, :2] - c, axis=1) < 0.6 * r]
    if r < 0.01 or inner < 0.75 * outer or len(inside) < 5 or np.median(inside[:, 2]) > OPENING_MAX_RATIO * top:
        return None
    return Opening((float(c[0]), float(c[1])), outer, max(outer - inner, 0.002), top)


def beyond_rim(opening: Opening, points: np.ndarray | None) -> np.ndarray:
    """The table xy (m, relative to the rim's centre) of the points standing out beyond the rim: a handle."""
    if points is None:
        return np.zeros((0, 2))
    q = np.asarray(points, float).reshape(-1, 3)[:, :2] - np.asarray(opening.centre, float)
    return q[np.linalg.norm(q, axis=1) > opening.outer_m + RIM_BAND_M]


def rim_pinch(opening: Opening, axis_xy, points: np.ndarray | None = None,
              reach_in_m: float = 0.0) -> tuple[tuple[float, float], float, float]:
    """(rim point table m, closing yaw deg, pads' height m) of a pinch across the wall, at the wall's middle where
    the wall's normal is level and normal to a vertical plane ``reach_in_m`` inside the point that holds the
    arm's pan axis (``axis_xy``, table m): a 5-DoF arm keeps its closing axis level only as the normal of its own
    plane (``kinematics.level_jaw_axes``), its approach then free to tilt in that plane; with ``reach_in_m`` 0 the
    point where a line from the axis is tangent to the rim. Of the two such points, the one with fewer of
    ``points`` beyond the rim on its side (away from a handle)."""
    c = np.asarray(opening.centre, float)
    d = c - np.asarray(axis_xy, float)
    dist = float(np.linalg.norm(d))
    mid = opening.outer_m - opening.wall_m / 2.0
    if dist <= abs(mid - reach_in_m):
        raise GraspMaskError(f"the rim's centre is {dist * 1000:.0f} mm from the arm's pan axis: no rim point to pinch")
    beta = math.acos((mid - reach_in_m) / dist)  # between the inward normal and the axis -> centre line

    def rim_point(side: float) -> np.ndarray:
        a = math.atan2(d[1], d[0]) + side * beta
        return c - mid * np.array([math.cos(a), math.sin(a)])

    out = beyond_rim(opening, points)

    def beyond(side: float) -> int:
        return int(np.sum(out @ (rim_point(side) - c) > 0.0))

    p = rim_point(min((1.0, -1.0), key=beyond))
    yaw = wrap_half_turn(math.degrees(math.atan2(c[1] - p[1], c[0] - p[0])))
    return (float(p[0]), float(p[1])), yaw, max(opening.top_m - RIM_PINCH_DEPTH_M, 0.005)


def wrap_turn(deg: float) -> float:
    """A directed angle -> (-180, 180] degrees."""
    return _wrap(deg, 360.0)


def jaw_heading_base(q_rad) -> float:
    """Base-frame heading (deg, directed) of the gripper frame's x axis, from the moving jaw towards the fixed
    one (the moving pad lies along -x of the fixed one's face), for arm joints in radians."""
    axis = fk(q_rad)[:3, JAW_AXIS]
    return math.degrees(math.atan2(axis[1], axis[0]))


HEADING_TOL_DEG = 8.0  # a rim pinch's closing axis this far off the wall's normal still closes across the wall


def roll_for_jaw_heading(solve, want_base_deg: float, roll_lo_deg: float, roll_hi_deg: float, step_deg: float = 15.0,
                         tol_deg: float = HEADING_TOL_DEG) -> float:
    """Wrist roll (deg) whose IK pose ``solve(roll_deg) -> q_rad`` points the jaws' x axis nearest the directed
    heading ``want_base_deg``: which jaw goes where matters for a rim pinch (the fixed one inside), so unlike
    ``roll_for_jaw_yaw`` two rolls 180 deg apart are not equivalent. With the approach held (tilted) the pose
    leaves the roll little freedom, so the calibrated range is scanned for the best pose, then refined;
    ``GraspMaskError`` when no pose in reach comes within ``tol_deg``."""
    def miss(roll: float) -> tuple[float, float]:
        try:
            return wrap_turn(want_base_deg - jaw_heading_base(solve(roll))), roll
        except UnreachableError:
            return 360.0, roll

    best = min((miss(r) for r in np.arange(roll_lo_deg, roll_hi_deg + 1e-9, step_deg)), key=lambda m: abs(m[0]))
    for _ in range(4):  # +roll turns the jaws counter-clockwise seen from above (roll_for_jaw_yaw)
        if abs(best[0]) < 0.5 or abs(best[0]) > 180.0:
            break
        cand = miss(min(max(best[1] + best[0], roll_lo_deg), roll_hi_deg))
        if abs(cand[0]) >= abs(best[0]):
            break
        best = cand
    if abs(best[0]) > tol_deg:
        found = "no pose in reach" if abs(best[0]) > 180.0 else f"the nearest pose {abs(best[0]):.1f} deg off"
        raise GraspMaskError(f"jaw heading {want_base_deg:.1f} deg (base) within {tol_deg:g} deg: {found} in the "
                             f"calibrated wrist roll [{roll_lo_deg:.1f}, {roll_hi_deg:.1f}] deg")
    return float(best[1])


RIM_TILT_DEG = 20.0  # the approach leans this far out in the arm's plane: both rim points in reach


@dataclass(frozen=True)
class RimGrasp:
    point: tuple[float, float]  # table m, the wall's middle where the pads close
    inward_yaw_deg: float  # table frame, directed: the jaws' x axis, from the moving jaw (outside) to the fixed one
    height_m: float  # the pads' centre above the table
    descent_offset: tuple[float, float, float]  # gripper-frame point put on ``point`` on the way down
    wall_m: float


# The fixed jaw goes down this far inside the rim's inner edge: a container's inside narrows under a rounded
# lip, and a convex-piece collision model of a thin wall fills its inside along chords (V-HACD's pieces of the
# sample mug reach ~4 mm inside the inner wall).
RIM_INSIDE_M = 0.007


def plan_rim_grasp(opening: Opening, axis_xy, points: np.ndarray | None = None,
                   inside_m: float = RIM_INSIDE_M) -> RimGrasp:
    """A pinch across a container's wall (``rim_pinch``) with the fixed jaw inside: on the way down the fixed
    jaw's face is ``inside_m`` inside the rim's inner edge (as the depth reads it); closing, the moving jaw
    (outside) presses the wall against it.
    ``axis_xy``: the arm's pan axis on the table, the wall's normal there normal to the arm's plane."""
    descent = tuple(float(v) for v in descent_point(opening.wall_m, inside_m))
    point, _, height = rim_pinch(opening, axis_xy, points, reach_in_m=ROLL_AXIS_X_M - descent[0])
    c = np.asarray(opening.centre, float)
    inward = c - np.asarray(point, float)
    yaw = math.degrees(math.atan2(inward[1], inward[0]))
    return RimGrasp(point, yaw, height, descent, opening.wall_m)


def container_centre(opening: Opening, points: np.ndarray | None) -> tuple[float, float]:
    """The middle of a container's footprint (table m), its box centre taking in a handle: the rim's centre moved
    half the handle's reach beyond the rim (the 99.5th percentile of the points beyond it, along their mean
    direction); the rim's centre when nothing stands out of it."""
    c = np.asarray(opening.centre, float)
    out = beyond_rim(opening, points)
    if len(out) < 5:
        return float(c[0]), float(c[1])
    d = out.mean(axis=0) / max(float(np.linalg.norm(out.mean(axis=0))), 1e-12)
    reach = float(np.percentile(out @ d, 99.5)) - opening.outer_m
    m = c + 0.5 * max(reach, 0.0) * d
    return float(m[0]), float(m[1])
