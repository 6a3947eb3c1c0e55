import math

import numpy as np
import pytest

from clon.robot.grasp import (
    DepthError,
    GraspMaskError,
    camera_pose_from_homography,
    grasp_height_from_depth,
    jaw_yaw_base,
    mask_grasp_axis,
    principal_axes,
    roll_for_jaw_yaw,
    wrap_half_turn,
)
from clon.robot.kinematics import DOWN, solve_ik
from clon.robot.sim.scene import camera_homography

cv2 = pytest.importorskip("cv2")

H_T2P = camera_homography()  # table -> pixel of the synthetic tilted camera
H_P2T = np.linalg.inv(H_T2P)
K = np.array([[820.0, 0, 320], [0, 820.0, 240], [0, 0, 1.0]])


def table_mask(corners_xy, size=(640, 480)):
    px = cv2.perspectiveTransform(np.asarray(corners_xy, np.float64).reshape(-1, 1, 2), H_T2P).reshape(-1, 2)
    m = np.zeros(size[::-1], np.uint8)
    cv2.fillPoly(m, [np.round(px).astype(np.int32)], 1)
    return m.astype(bool)


def rect(cx, cy, w, h, yaw_deg):
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    pts = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return pts @ np.array([[c, s], [-s, c]]) + [cx, cy]


@pytest.mark.parametrize("yaw", [0.0, 17.0, 45.0, 80.0, 120.0, -35.0])
def test_rotated_rectangle_gives_its_short_axis_within_2_deg(yaw):
    # long side (6 cm) along `yaw`: the jaws must close along yaw + 90 (the 2.5 cm side)
    est = mask_grasp_axis(table_mask(rect(0.22, 0.17, 0.06, 0.025, yaw)), H_P2T)
    assert not est.ambiguous
    assert abs(wrap_half_turn(est.close_yaw_deg - (yaw + 90.0))) < 2.0
    assert est.long_m == pytest.approx(0.06 * 4 / math.sqrt(12), rel=0.1)


@pytest.mark.parametrize("shape", ["square", "disc"])
def test_square_and_disc_are_ambiguous_and_default_to_zero(shape):
    if shape == "square":
        mask = table_mask(rect(0.2, 0.15, 0.04, 0.04, 30.0))
    else:
        a = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        mask = table_mask(np.c_[0.2 + 0.02 * np.cos(a), 0.15 + 0.02 * np.sin(a)])
    est = mask_grasp_axis(mask, H_P2T)
    assert est.ambiguous and est.close_yaw_deg == 0.0


def test_empty_mask_is_a_named_error():
    with pytest.raises(GraspMaskError, match="too few"):
        principal_axes(np.zeros((2, 2)))


def test_wrap_half_turn():
    assert wrap_half_turn(90.0) == 90.0 and wrap_half_turn(-90.0) == 90.0
    assert wrap_half_turn(181.0) == pytest.approx(1.0) and wrap_half_turn(-100.0) == pytest.approx(80.0)


def _camera():
    # the synthetic camera of sim_scene.camera_homography, rebuilt independently: R, t with X_cam = R X + t
    t = math.radians(6.0)
    r_wc = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]) @ np.array(
        [[1.0, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    cam = np.array([0.20, 0.15 - 0.75 * math.sin(t), 0.75 * math.cos(t)])
    return r_wc.T, -r_wc.T @ cam


def test_camera_pose_from_homography_recovers_the_camera():
    r, t = camera_pose_from_homography(H_P2T, K)
    r0, t0 = _camera()
    assert np.allclose(r, r0, atol=1e-6) and np.allclose(t, t0, atol=1e-6)


def depth_of_box(top_z, corners_xy):
    """z-depth image of the table with a box of height top_z, and the box's mask."""
    r, t = _camera()
    v, u = np.mgrid[0:480, 0:640].astype(float)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # camera frame, z = 1
    origin = -r.T @ t
    dirs = rays @ r  # table frame (R^T d)
    depth = np.empty(u.shape)
    for z_plane in (0.0, top_z):
        s = (z_plane - origin[2]) / dirs[..., 2]
        hit = origin[:2] + s[..., None] * dirs[..., :2]
        inside = cv2.pointPolygonTest  # noqa: F841  (kept simple: axis-aligned box below)
        (x0, y0), (x1, y1) = corners_xy.min(0), corners_xy.max(0)
        on_box = (hit[..., 0] >= x0) & (hit[..., 0] <= x1) & (hit[..., 1] >= y0) & (hit[..., 1] <= y1)
        if z_plane == 0.0:
            depth[:] = s
        else:
            depth[on_box] = s[on_box]
            mask = on_box
    return depth, mask


def test_grasp_height_from_depth_of_a_4cm_box():
    depth, mask = depth_of_box(0.04, rect(0.22, 0.17, 0.05, 0.03, 0.0))
    grasp, top = grasp_height_from_depth(depth, mask, K, H_P2T)
    assert top == pytest.approx(0.04, abs=1e-3)
    assert grasp == pytest.approx(0.02, abs=1e-3)


def test_depth_errors_are_named():
    depth, mask = depth_of_box(0.04, rect(0.22, 0.17, 0.05, 0.03, 0.0))
    with pytest.raises(DepthError, match="valid depth"):
        grasp_height_from_depth(np.zeros_like(depth), mask, K, H_P2T)
    with pytest.raises(DepthError, match="px"):
        grasp_height_from_depth(depth[:-1], mask, K, H_P2T)


@pytest.mark.parametrize("want", [0.0, 30.0, -60.0, 89.0])
def test_roll_for_jaw_yaw_turns_the_jaws_to_the_wanted_yaw(want):
    target = np.array([0.2, 0.05, 0.02])

    def solve(roll_deg):
        return solve_ik(target, DOWN, math.radians(roll_deg)).q

    roll = roll_for_jaw_yaw(solve, want, -157.0, 162.0)
    assert abs(wrap_half_turn(jaw_yaw_base(solve(roll)) - want)) < 1.0


def _scene_grasp(**kw):
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.pick import choose_grasp, locate_target
    from clon.robot.sim.scene import SIM_BASE, ColourStandInDetector, render_scene
    from clon.robot.table_calibration import DEFAULT_LAYOUT, calibrate_table

    scene = render_scene((0.22, 0.17), target_size=0.06, target_width=0.025, yaw_deg=15.0)
    table = calibrate_table(scene.image_bgr, DEFAULT_LAYOUT)
    rgb = np.ascontiguousarray(scene.image_bgr[..., ::-1])
    xy, rec = locate_target(rgb, ColourStandInDetector("box"), "box", table)
    cal = default_calibration()
    return choose_grasp(rec, xy, rgb.shape[:2], table, SIM_BASE, cal, **kw), xy, cal


def test_pick_plan_closes_the_jaws_across_the_detected_boxs_short_side():
    from clon.robot.pick import PickConfig, plan_pick
    from clon.robot.sim.scene import SIM_BASE

    g, xy, cal = _scene_grasp()
    assert abs(wrap_half_turn(g.close_yaw_table_deg - 105.0)) < 2.0  # long side at 15 deg
    assert g.height_m == 0.015 and any("short side" in n for n in g.notes)
    plan = plan_pick(xy, (0.30, 0.10), SIM_BASE, cal, PickConfig(yaw_deg=g.roll_deg, grasp_height=g.height_m))
    grasp_wp = next(w for w in plan.waypoints if w.label == "close")
    want_base = wrap_half_turn(105.0 + SIM_BASE.yaw_deg)
    assert abs(wrap_half_turn(jaw_yaw_base(np.radians(grasp_wp.joints_deg)) - want_base)) < 2.0


def test_flags_override_the_mask():
    g, _, _ = _scene_grasp(yaw_table_deg=0.0, height_m=0.03)
    assert g.close_yaw_table_deg == 0.0 and g.height_m == 0.03
    g, _, _ = _scene_grasp(roll_deg=10.0)
    assert g.close_yaw_table_deg is None and g.roll_deg == 10.0


def test_grasp_yaw_and_raw_yaw_flags_exclude_each_other(capsys):
    from clon.cli import main

    rc = main(["robot", "pick", "--sim", "--object", "box", "--place", "0.3", "0.1", "--dry-run",
               "--grasp-yaw", "10", "--yaw", "5"])
    assert rc == 2 and "exclude each other" in capsys.readouterr().err


def _mug_points(centre=(0.20, 0.15), r_out=0.041, wall=0.002, height=0.10, handle=(1.0, 0.0), n=3000, seed=0):
    """What a camera above sees of a mug (table m): the rim ring, the inside bottom, the outer wall's top band,
    and a handle sticking 40 mm out along ``handle``."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    ring_r = rng.uniform(r_out - wall, r_out, n)
    rim = np.c_[ring_r * np.cos(a), ring_r * np.sin(a), np.full(n, height)]
    rr = np.sqrt(rng.uniform(0, (r_out - wall) ** 2, n))
    bottom = np.c_[rr * np.cos(a), rr * np.sin(a), np.full(n, 0.008)]
    h = np.asarray(handle, float) / np.linalg.norm(handle)
    s = rng.uniform(r_out, r_out + 0.04, 200)
    handle_pts = np.c_[s * h[0], s * h[1], rng.uniform(0.02, 0.08, 200)]
    return np.vstack([rim, bottom, handle_pts]) + np.r_[centre, 0.0]


def test_a_mug_is_found_as_an_opening_and_a_flat_top_is_not():
    from clon.robot.grasp import find_opening

    o = find_opening(_mug_points())
    assert o is not None and o.centre == pytest.approx((0.20, 0.15), abs=1e-3)
    assert o.outer_m == pytest.approx(0.041, abs=1e-3) and o.top_m == pytest.approx(0.10, abs=1e-3)
    assert o.wall_m == pytest.approx(0.002, abs=1e-3)
    rng = np.random.default_rng(1)
    block = np.c_[rng.uniform(0.18, 0.23, 3000), rng.uniform(0.14, 0.16, 3000), np.full(3000, 0.03)]
    assert find_opening(block) is None  # a jenga block's flat top fills its circle
    cup_full = _mug_points()
    cup_full[:, 2] = np.maximum(cup_full[:, 2], 0.09)  # no deep inside: a cylinder, not a container
    assert find_opening(cup_full) is None


@pytest.mark.parametrize("handle, side", [((1.0, 0.0), -1.0), ((-1.0, 0.0), 1.0)])
def test_the_rim_is_pinched_where_the_line_from_the_axis_is_tangent_away_from_the_handle(handle, side):
    from clon.robot.grasp import find_opening, rim_pinch

    pts = _mug_points(handle=handle)
    axis = np.array([0.20, -0.10])  # the arm's pan axis straight "below" the mug in the table frame
    opening = find_opening(pts)
    point, yaw, height = rim_pinch(opening, axis, pts)
    p, c = np.asarray(point), np.asarray(opening.centre)
    assert np.linalg.norm(p - c) == pytest.approx(opening.outer_m - opening.wall_m / 2, abs=1e-6)  # mid-wall
    assert abs((p - axis) @ (c - p)) < 1e-9  # the line from the axis is tangent there: the wall normal is level
    assert np.sign(p[0] - c[0]) == side  # on the side without the handle
    assert abs(wrap_half_turn(yaw - math.degrees(math.atan2(*(c - p)[::-1])))) < 1e-6  # closing across the wall
    assert height == pytest.approx(0.10 - 0.012, abs=1e-3)
    # a point beside the roll axis: the wall's normal is normal to a plane through the axis that far inside
    q = np.asarray(rim_pinch(opening, axis, pts, reach_in_m=0.0175)[0])
    n = (c - q) / np.linalg.norm(c - q)
    assert abs((q + 0.0175 * n - axis) @ n) < 1e-9 and np.sign(q[0] - c[0]) == side


def test_a_rim_grasp_puts_the_fixed_jaw_inside():
    from clon.robot.grasp import FIXED_JAW_FACE_M, RIM_INSIDE_M, find_opening, plan_rim_grasp

    pts = _mug_points(handle=(1.0, 0.0))
    opening = find_opening(pts)
    g = plan_rim_grasp(opening, (0.20, -0.10), pts)
    c, p = np.asarray(opening.centre), np.asarray(g.point)
    a = math.radians(g.inward_yaw_deg)
    inward = np.array([math.cos(a), math.sin(a)])
    assert inward @ (c - p) == pytest.approx(np.linalg.norm(c - p))  # the gripper's x points at the centre
    # the gripper frame's descent point is on the rim point: the fixed jaw's face lies along +x of it
    face = p + inward * (-FIXED_JAW_FACE_M - g.descent_offset[0])
    inner = opening.outer_m - opening.wall_m
    assert np.linalg.norm(face - c) == pytest.approx(inner - RIM_INSIDE_M, abs=1e-6)
    assert g.height_m == pytest.approx(opening.top_m - 0.012)


def test_the_jaw_heading_roll_is_directed_and_refuses_what_it_cannot_reach():
    from clon.robot.grasp import jaw_heading_base, roll_for_jaw_heading, wrap_turn

    def solve(roll_deg):  # straight down over the base's x axis: the roll turns the jaws about the vertical
        return solve_ik([0.2, 0.0, 0.05], DOWN, math.radians(roll_deg)).q

    for want in (60.0, -120.0):  # 180 deg apart: the same undirected yaw, two different rolls
        roll = roll_for_jaw_heading(solve, want, -157.0, 162.0)
        assert abs(wrap_turn(jaw_heading_base(solve(roll)) - want)) < 1.0
    with pytest.raises(GraspMaskError, match="wrist roll"):
        roll_for_jaw_heading(solve, 60.0, -10.0, 10.0)  # the roll range left cannot turn the jaws there


def test_the_container_centre_takes_in_the_handle():
    from clon.robot.grasp import container_centre, find_opening

    pts = _mug_points(centre=(0.20, 0.15), handle=(0.0, 1.0))  # handle 40 mm out along +y
    c = container_centre(find_opening(pts), pts)
    assert c[0] == pytest.approx(0.20, abs=1e-3) and c[1] == pytest.approx(0.15 + 0.02, abs=1.5e-3)
    no_handle = _mug_points()[:-200]
    assert container_centre(find_opening(no_handle), no_handle) == pytest.approx((0.20, 0.15), abs=1e-3)
