"""A grasp from a detection's 6D pose: planned in the object's own frame instead of on the mask's axes.

A pose (R, t: model -> camera, BOP's ``cam_R_m2c`` / ``cam_t_m2c``, mm) and the camera's pose over the table
(X_cam = R_ct X_table + t_ct in m, from the table homography and K: ``grasp.camera_pose_from_homography``)
put the object's model points on the table. The jaws then close across the narrowest horizontal extent of
the whole posed model (the fixed jaw comes down beside all of it), at a fraction of its top (a percentile of the
model's top view, ``TOP_PERCENTILE``, read as ``grasp.grasp_height_from_points`` reads it from the depth, where a
teddy's raised head and feet are a few cells of its footprint), along the jaws at the median of the surface the
camera sees (``visible_from_camera``, where the mask grasp takes the depth's median), with the jaw yaw and the
object's own yaw following from R; a placement can ask for a target yaw of the object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from clon.errors import ClonError
from clon.robot.grasp import extent_along, wrap_half_turn

BELOW_TABLE_TOL_M = 0.01  # a model sinking deeper than this under the table plane is a wrong pose
ROTATION_TOL = 1e-3  # max |R R^T - I| of an accepted rotation
YAW_STEP_DEG = 1.0
FOOTPRINT_CELL_M = 0.001  # the top-view grid the model's points are counted on
# Percent of the footprint's cells left out at each end of an extent. 0: the fixed jaw comes down beside all of
# the model (measured: with the mask grasp's 1 % the built-in duck's 44 mm put the fixed jaw on its side).
FOOTPRINT_TRIM_PCT = 0.0
# The top-view height map: model points are spread over the whole surface (top, sides, underside), so a cell's
# highest point is on the top surface only when the cell holds several of them; about this many points per cell
# of the footprint's bounding box (measured: the lying teddy's 90th-percentile top over 5 mm cells of 4000 points
# is 47.8 mm, the rendered depth's 48.3 mm; over 1 mm cells 43.5 mm, the cells' highest points being side points)
TOP_VIEW_POINTS_PER_CELL = 15.0
TOP_VIEW_CELL_M = (0.003, 0.010)  # m, the top-view cell's size bounds
# Of the top view's heights, the object's top: 90, as grasp.grasp_height_from_points takes it from the depth (the
# lying teddy's raised head and feet are a few cells: its grasp goes from 29.5 to 24.2 mm, the mask grasp's; the
# highest point (100) held it in 7 of 20 seed-0 scenes, 90 with the visible median below in 19; sim_pick/diagnosis.md)
TOP_PERCENTILE = 90.0


class PoseGraspError(ClonError):
    """A pose the grasp cannot be planned from (not a rotation, not finite, under the table)."""


@dataclass(frozen=True)
class PoseGrasp:
    centre_table: tuple[float, float]  # m, the middle of the straddled part
    close_yaw_deg: float  # table frame, direction the jaws close along, (-90, 90]
    width_m: float  # extent across the jaws
    length_m: float  # extent along the jaws
    height_m: float  # grasp height above the table
    top_m: float  # the model's highest point above the table
    seen_top_m: float  # the top a camera straight above sees: ``TOP_PERCENTILE`` of the top view's heights
    object_yaw_deg: float  # table-frame yaw of the model's x axis (for a placement's target yaw)


def check_pose(R, t_mm) -> tuple[np.ndarray, np.ndarray]:
    """(R [3,3], t [3]) as floats; ``PoseGraspError`` naming what is wrong with them."""
    R, t = np.asarray(R, float), np.asarray(t_mm, float)
    if R.shape != (3, 3) or t.shape != (3,):
        raise PoseGraspError(f"pose: R is {list(R.shape)}, t is {list(t.shape)}; expected [3, 3] and [3]")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise PoseGraspError("pose: R or t is not finite (a detection without a pose)")
    err = float(np.abs(R @ R.T - np.eye(3)).max())
    if err > ROTATION_TOL or np.linalg.det(R) < 0:
        raise PoseGraspError(f"pose: R is not a rotation (|R R^T - I| = {err:.2g}, det {np.linalg.det(R):.3f})")
    return R, t


def model_points_table(R, t_mm, points_mm: np.ndarray, cam_R: np.ndarray, cam_t: np.ndarray) -> np.ndarray:
    """Model points (mm, model frame) -> table frame (m) through the pose and the camera's table pose."""
    x_cam = (np.asarray(points_mm, float).reshape(-1, 3) @ np.asarray(R, float).T + np.asarray(t_mm, float)) / 1000.0
    return (x_cam - np.asarray(cam_t, float)) @ np.asarray(cam_R, float)  # R_ct^T (X - t), row-wise


def narrowest_direction(points_xy: np.ndarray, step_deg: float = YAW_STEP_DEG, trim: float = 0.0) -> tuple[float, float]:
    """(yaw deg in (-90, 90], width m): the horizontal direction along which the points are thinnest, each extent
    the ``trim``-th to (100 - ``trim``)-th percentile span."""
    p = np.asarray(points_xy, float).reshape(-1, 2)
    yaws = np.arange(0.0, 180.0, step_deg)
    a = np.radians(yaws)
    s = p @ np.stack([np.cos(a), np.sin(a)])  # [N, yaws]
    lo, hi = np.percentile(s, [trim, 100.0 - trim], axis=0)
    widths = hi - lo
    i = int(np.argmin(widths))
    return wrap_half_turn(float(yaws[i])), float(widths[i])


def footprint_cells(points_xy: np.ndarray, cell_m: float = FOOTPRINT_CELL_M) -> np.ndarray:
    """The centres of the ``cell_m`` grid cells the points fall in: the top view's footprint, each area counted
    once however finely the mesh is tessellated there (a duck's vertices crowd on its head)."""
    return np.unique(np.floor(np.asarray(points_xy, float) / cell_m), axis=0) * cell_m + cell_m / 2.0


def top_view_cell(points_xy: np.ndarray, lo: float, hi: float) -> float:
    """A grid cell side (in ``points_xy``'s unit, within [lo, hi]) that holds ~``TOP_VIEW_POINTS_PER_CELL`` points."""
    area = float(np.prod(np.ptp(points_xy, axis=0)))
    return float(np.clip(math.sqrt(area * TOP_VIEW_POINTS_PER_CELL / len(points_xy)), lo, hi))


def top_view_heights(points: np.ndarray, cell_m: float | None = None) -> np.ndarray:
    """The highest point (m) in each occupied cell of a top-view grid: the height map a camera straight above
    sees. ``cell_m`` None: sized so a cell holds ~``TOP_VIEW_POINTS_PER_CELL`` points (see that constant)."""
    p = np.asarray(points, float).reshape(-1, 3)
    if cell_m is None:
        cell_m = top_view_cell(p[:, :2], *TOP_VIEW_CELL_M)
    _, inv = np.unique(np.floor(p[:, :2] / cell_m), axis=0, return_inverse=True)
    top = np.full(int(inv.max()) + 1, -np.inf)
    np.maximum.at(top, inv.ravel(), p[:, 2])
    return top


def visible_from_camera(R, t_mm, points_mm: np.ndarray, cell_mm: float | None = None) -> np.ndarray:
    """Indices of the posed model points a depth camera at the pose's camera centre sees: the nearest point on
    each ray cell (a z-buffer, cells ``cell_mm`` wide at the median depth; None: sized as ``top_view_heights``'
    cells), one point per cell as a depth image has one per pixel, however finely the mesh is sampled there;
    so a grasp read from them reads what the mask grasp reads from the depth."""
    x = np.asarray(points_mm, float).reshape(-1, 3) @ np.asarray(R, float).T + np.asarray(t_mm, float)
    idx = np.flatnonzero(x[:, 2] > 0)
    if not len(idx):
        return idx
    z = x[idx, 2]
    zm = float(np.median(z))
    ray = x[idx, :2] / z[:, None] * zm  # mm at the median depth
    if cell_mm is None:
        cell_mm = top_view_cell(ray, *(1000.0 * c for c in TOP_VIEW_CELL_M))
    _, inv = np.unique(np.floor(ray / cell_mm), axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.lexsort((z, inv))  # by cell, nearest first
    first = np.r_[True, inv[order][1:] != inv[order][:-1]]
    return idx[order[first]]


def object_yaw_deg(R, cam_R: np.ndarray) -> float:
    """Table-frame yaw (deg) of the model's x axis (its y axis less 90 deg when x stands nearly upright)."""
    axes = np.asarray(cam_R, float).T @ np.asarray(R, float)  # model axes in the table frame (columns)
    x = axes[:, 0]
    if math.hypot(x[0], x[1]) >= 0.3:
        return math.degrees(math.atan2(x[1], x[0]))
    y = axes[:, 1]
    return math.degrees(math.atan2(y[1], y[0])) - 90.0


def plan_pose_grasp(R, t_mm, points_mm: np.ndarray, cam_R: np.ndarray, cam_t: np.ndarray, fraction: float = 0.5,
                    floor_m: float = 0.005, top_percentile: float | None = None) -> PoseGrasp:
    """The grasp of the object the pose puts on the table: across its narrowest horizontal extent (the whole
    model's: the fixed jaw comes down beside all of it, not only beside the part at the pads' height), at
    ``fraction`` of the top seen from above (``top_percentile`` of ``top_view_heights``, None:
    ``TOP_PERCENTILE``); ``PoseGraspError`` for a pose under the table."""
    R, t = check_pose(R, t_mm)
    pts = model_points_table(R, t, points_mm, cam_R, cam_t)
    if len(pts) < 4:
        raise PoseGraspError(f"pose grasp: the model has {len(pts)} points, need >= 4")
    bottom, top = float(pts[:, 2].min()), float(pts[:, 2].max())
    if bottom < -BELOW_TABLE_TOL_M:
        raise PoseGraspError(f"pose below the table: the posed model's lowest point is {-bottom * 1000:.0f} mm under "
                             f"the table plane (tolerance {BELOW_TABLE_TOL_M * 1000:.0f} mm): a wrong pose")
    if top <= 0.0:
        raise PoseGraspError(f"pose below the table: the posed model's top is {top * 1000:.0f} mm, not above the table")
    cells = footprint_cells(pts[:, :2])
    yaw, width = narrowest_direction(cells, trim=FOOTPRINT_TRIM_PCT)
    mid_u = extent_along(cells, yaw, FOOTPRINT_TRIM_PCT)[1]
    length = extent_along(cells, yaw + 90.0, FOOTPRINT_TRIM_PCT)[0]
    a = math.radians(yaw)
    u, v = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    # across the jaws: the middle of the extent (each jaw clears its side); along them: the median of the model
    # points the camera sees, where the bulk is, as the mask grasp takes the median of the depth's points (the
    # footprint's 1 mm cells hold ~1 surface sample each: their median weights tall parts, 5-8 mm off the mask
    # grasp's point on the lying teddy; seed 0, 20 scenes: teddy 19/20 this way, 14/20 by the footprint's;
    # sim_pick/diagnosis.md)
    seen_pts = pts[visible_from_camera(R, t, points_mm)]
    along = seen_pts[:, :2] if len(seen_pts) >= 4 else cells
    c = mid_u * u + float(np.median(along @ v)) * v
    pct = TOP_PERCENTILE if top_percentile is None else top_percentile
    seen = float(np.percentile(top_view_heights(pts), pct))
    return PoseGrasp((float(c[0]), float(c[1])), yaw, width, length, max(floor_m, fraction * seen),
                     top, seen, object_yaw_deg(R, cam_R))


def place_turn_deg(object_yaw: float, target_yaw: float) -> float:
    """The wrist turn (deg, in (-180, 180]) that stands an object of yaw ``object_yaw`` at ``target_yaw``."""
    d = math.fmod(float(target_yaw) - float(object_yaw), 360.0)
    if d <= -180.0:
        d += 360.0
    elif d > 180.0:
        d -= 360.0
    return d


def record_pose(rec: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(R, t_mm) of a detection record's ``pose`` ({R: 9 row-major, t: [3] mm}, as ``Detections.to_records``
    writes it), or None when the record has none."""
    pose = rec.get("pose")
    if not pose:
        return None
    try:
        R = np.asarray(pose["R"], float).reshape(3, 3)
        t = np.asarray(pose["t"], float).reshape(3)
    except (KeyError, TypeError, ValueError) as exc:
        raise PoseGraspError(f"detection {rec.get('name')!r}: its pose is not {{R: 9 numbers, t: 3 numbers}} ({exc})") from None
    return R, t


__all__ = ["PoseGrasp", "PoseGraspError", "check_pose", "model_points_table", "narrowest_direction", "object_yaw_deg",
           "plan_pose_grasp", "place_turn_deg", "record_pose", "footprint_cells",
           "top_view_heights", "visible_from_camera"]
