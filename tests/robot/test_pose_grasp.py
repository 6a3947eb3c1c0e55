"""The grasp from a 6D pose: hand-made poses of a box over a table seen by a camera looking straight down."""

import math

import numpy as np
import pytest

from clon.robot.grasp import GraspMaskError, descent_point, hold_point, jaw_opening_for
from clon.robot.pose_grasp import (
    PoseGraspError,
    check_pose,
    place_turn_deg,
    plan_pose_grasp,
    record_pose,
)

# the camera 0.7 m over table (0.2, 0.15), OpenCV axes: x = table x, y = -table y, z = down
CAM_R = np.diag([1.0, -1.0, -1.0])
CAM_T = -CAM_R @ np.array([0.2, 0.15, 0.7])
# a box 40 mm (model x) x 100 mm (y) x 30 mm (z), corners and face centres, centred on its origin
BOX_MM = np.array([[sx * 20.0, sy * 50.0, sz * 15.0] for sx in (-1, 0, 1) for sy in (-1, 0, 1) for sz in (-1, 0, 1)])


def rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_on_table(yaw_deg: float, centre=(0.25, 0.10, 0.015), r_model=None):
    """(R, t mm) model -> camera of the box turned ``yaw_deg`` about the table's z with its centre at ``centre``."""
    r_table = rot_z(yaw_deg) @ (np.eye(3) if r_model is None else r_model)
    return CAM_R @ r_table, (CAM_R @ np.asarray(centre) + CAM_T) * 1000.0


@pytest.mark.parametrize("yaw", [30.0, -30.0, 120.0, 0.0])
def test_a_box_turned_about_z_is_grasped_across_its_short_side(yaw):
    R, t = pose_on_table(yaw)
    g = plan_pose_grasp(R, t, BOX_MM, CAM_R, CAM_T)
    diff = math.fmod(g.close_yaw_deg - yaw, 180.0)
    assert min(abs(diff), 180.0 - abs(diff)) < 1.01  # the model's x (40 mm side), mod 180
    assert g.width_m == pytest.approx(0.040, abs=1.5e-3) and g.length_m == pytest.approx(0.100, abs=3e-3)
    assert g.height_m == pytest.approx(0.015, abs=1e-6) and g.top_m == pytest.approx(0.030, abs=1e-6)
    assert g.centre_table == pytest.approx((0.25, 0.10), abs=1e-3)  # the 1 mm footprint grid
    assert math.fmod(g.object_yaw_deg - yaw + 360.0, 360.0) == pytest.approx(0.0, abs=1e-6)


def test_a_box_standing_on_its_end_is_grasped_across_its_narrowest_side():
    # model y up: the 40 x 30 mm footprint; the jaws close across the 30 mm (model z) side
    up_y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    R, t = pose_on_table(30.0, (0.2, 0.1, 0.05), up_y)
    g = plan_pose_grasp(R, t, BOX_MM, CAM_R, CAM_T)
    assert g.width_m == pytest.approx(0.030, abs=1.5e-3)
    assert g.height_m == pytest.approx(0.05, abs=1e-6)


def test_a_pose_below_the_table_is_refused_by_name():
    R, t = pose_on_table(30.0, (0.25, 0.10, -0.05))
    with pytest.raises(PoseGraspError, match="pose below the table: .* 65 mm under"):
        plan_pose_grasp(R, t, BOX_MM, CAM_R, CAM_T)


def test_a_pose_that_is_not_a_rotation_or_not_finite_is_refused():
    R, t = pose_on_table(0.0)
    with pytest.raises(PoseGraspError, match="not a rotation"):
        check_pose(2.0 * R, t)
    with pytest.raises(PoseGraspError, match="not finite"):
        check_pose(np.full((3, 3), np.nan), t)
    with pytest.raises(PoseGraspError, match="expected"):
        check_pose(R[:2], t)


def test_the_place_turn_takes_the_object_to_its_target_yaw():
    assert place_turn_deg(30.0, 90.0) == pytest.approx(60.0)
    assert place_turn_deg(170.0, -170.0) == pytest.approx(20.0)
    assert place_turn_deg(-170.0, 170.0) == pytest.approx(-20.0)


def test_a_record_pose_is_read_and_a_broken_one_named():
    R, t = pose_on_table(10.0)
    got = record_pose({"name": "box", "pose": {"R": R.reshape(9).tolist(), "t": t.tolist()}})
    assert np.allclose(got[0], R) and np.allclose(got[1], t)
    assert record_pose({"name": "box"}) is None
    with pytest.raises(PoseGraspError, match="'box'"):
        record_pose({"name": "box", "pose": {"R": [1, 2], "t": [0, 0, 0]}})


def test_the_jaws_open_as_wide_as_the_object_needs_and_refuse_a_wider_one():
    assert jaw_opening_for(0.050) == 70.0  # + 2 x 4 mm clearance: 58 mm of the 79 mm at 70 %
    assert jaw_opening_for(0.074) == 80.0
    assert jaw_opening_for(0.080) == 90.0
    assert jaw_opening_for(0.050, min_open=85.0) == 90.0
    with pytest.raises(GraspMaskError, match="84 mm across .* open 91 mm at most, less 4 mm"):
        jaw_opening_for(0.084)


def test_the_fixed_jaw_clears_the_object_on_the_way_down_and_holds_it_after():
    assert descent_point(0.05)[0] == pytest.approx(-(0.0064 + 0.004 + 0.025))
    assert hold_point(0.05)[0] == pytest.approx(-(0.0064 + 0.025))


def test_plan_pick_puts_the_descent_point_on_the_target_and_the_held_centre_on_the_place():
    from clon.robot.kinematics import fk, tool_point
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.pick import PickConfig, plan_pick
    from clon.robot.sim.scene import SIM_BASE

    cfg = PickConfig(grasp_width=0.05, grasp_height=0.015, place_turn_deg=40.0)
    plan = plan_pick((0.2, 0.17), (0.30, 0.10), SIM_BASE, default_calibration(), cfg)
    down = [w for w in plan.waypoints if w.label == "descend"][-1]
    placed = [w for w in plan.waypoints if w.label == "lower"][-1]
    assert tool_point(fk(np.radians(down.joints_deg)), descent_point(0.05)) == pytest.approx(down.xyz, abs=5e-4)
    assert tool_point(fk(np.radians(placed.joints_deg)), hold_point(0.05)) == pytest.approx(placed.xyz, abs=5e-4)
    assert placed.joints_deg[4] - down.joints_deg[4] == pytest.approx(40.0, abs=3.0)  # the wrist turned


def test_pick_grasp_pose_without_a_pose_is_refused_by_name():
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.pick import pick_grasp
    from clon.robot.sim.scene import SIM_BASE

    with pytest.raises(GraspMaskError, match="--grasp pose: the detection of 'duck' comes without pose"):
        pick_grasp("pose", {"name": "duck", "bbox": [0, 0, 4, 4], "score": 1.0}, BOX_MM, (0.2, 0.1), (8, 8), None,
                   SIM_BASE, default_calibration(), k=np.eye(3))


def test_the_grasp_point_follows_the_footprint_not_where_the_mesh_has_most_vertices():
    from clon.robot.pose_grasp import footprint_cells

    # a 40 x 100 mm slab whose +y end is tessellated 50 times more finely (a duck's head)
    rng = np.random.default_rng(0)
    coarse = np.c_[rng.uniform(-20, 20, 8000), rng.uniform(-50, 50, 8000), rng.choice([-15.0, 15.0], 8000)]
    fine = np.c_[rng.uniform(-20, 20, 20000), rng.uniform(30, 50, 20000), rng.choice([-15.0, 15.0], 20000)]
    R, t = pose_on_table(0.0)
    g = plan_pose_grasp(R, t, np.vstack([coarse, fine]), CAM_R, CAM_T)
    assert g.centre_table[1] == pytest.approx(0.10, abs=0.003)  # the slab's middle, not the crowded end (0.13)
    assert len(footprint_cells(np.array([[0.0001, 0.0001], [0.0002, 0.0003], [0.01, 0.0]]))) == 2



def test_auto_falls_back_to_the_mask_when_the_pose_grasp_refuses_the_pose(monkeypatch):
    """--grasp auto: a refused pose (an estimate below the table) gives the mask grasp, said in its notes;
    --grasp pose keeps the refusal."""
    import clon.robot.pick as pick
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.sim.scene import SIM_BASE

    def refuse(*_a, **_kw):
        raise PoseGraspError("pose below the table: the posed model's lowest point is 20 mm under the table plane")

    monkeypatch.setattr(pick, "choose_pose_grasp", refuse)
    R, t = pose_on_table(0.0)
    rec = {"name": "jenga", "bbox": [0, 0, 4, 4], "score": 1.0, "pose": {"R": R.reshape(9).tolist(), "t": t.tolist()}}
    args = (rec, BOX_MM, (0.2, 0.1), (8, 8), None, SIM_BASE, default_calibration())
    choice = pick.pick_grasp("auto", *args, k=np.eye(3), roll_deg=0.0, height_m=0.02)
    assert choice.notes[0].startswith("pose grasp refused (pose below the table") and "from the mask instead" in choice.notes[0]
    assert choice.height_m == pytest.approx(0.02)
    with pytest.raises(PoseGraspError, match="pose below the table"):
        pick.pick_grasp("pose", *args, k=np.eye(3), roll_deg=0.0, height_m=0.02)


def _slab_surface(n: int, half=(20.0, 50.0, 15.0), seed: int = 0) -> np.ndarray:
    """``n`` points spread over the six faces of a box (mm), as model points sample a surface."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(half)
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * np.asarray(half)[axis]
    return p


def test_the_grasp_height_follows_the_top_the_camera_sees_not_a_spike():
    """A teddy's raised head is a few cells of its footprint: half its highest point (``top_percentile`` 100)
    grasps high, the 90th percentile of the top view (the default) at half the top the camera sees."""
    from clon.robot.pose_grasp import top_view_heights

    slab = _slab_surface(4000)
    spike = np.c_[np.zeros(40), np.full(40, 45.0), np.linspace(15.0, 45.0, 40)]  # a 3 cm post on one end
    R, t = pose_on_table(0.0)
    g = plan_pose_grasp(R, t, np.vstack([slab, spike]), CAM_R, CAM_T)
    assert plan_pose_grasp(R, t, np.vstack([slab, spike]), CAM_R, CAM_T, top_percentile=100.0).height_m == pytest.approx(0.030, abs=1e-3)
    assert g.top_m == pytest.approx(0.060, abs=1e-3)  # the post's tip
    assert g.seen_top_m == pytest.approx(0.030, abs=1e-3)  # the slab's top face
    assert g.height_m == pytest.approx(0.015, abs=1e-3)
    # over 1 mm cells most cells hold only side or bottom points: their highest is not the top face
    table_pts = np.c_[slab[:, :2] / 1000.0, (slab[:, 2] + 15.0) / 1000.0]
    assert np.mean(top_view_heights(table_pts, 0.001) > 0.0295) < 0.7
    assert np.mean(top_view_heights(table_pts) > 0.0295) > 0.85  # the rest: cells on the outline (side points)


def test_the_fixed_jaw_clears_a_sliver_sticking_out_of_the_body():
    """A paw tip sticking 8 mm out of a 40 mm body: the width and the jaws' middle take it in, so the fixed jaw
    comes down beside it and not on it."""
    slab = _slab_surface(6000)
    paw = np.c_[np.linspace(20.0, 28.0, 30), np.zeros(30), np.zeros(30)]
    R, t = pose_on_table(0.0)
    g = plan_pose_grasp(R, t, np.vstack([slab, paw]), CAM_R, CAM_T)
    assert g.width_m == pytest.approx(0.048, abs=1.5e-3)
    assert g.centre_table[0] == pytest.approx(0.254, abs=1.5e-3)


def test_the_camera_sees_the_faces_turned_to_it_one_point_per_ray_cell():
    """A box seen obliquely (camera over +y of it): the seen points are on its top and its +y side, none on the
    faces turned away, and a part sampled 20 times more finely gets no more of them than its area."""
    from clon.robot.pose_grasp import visible_from_camera

    half = np.array([20.0, 50.0, 15.0])
    slab = _slab_surface(6000)
    crowd = _slab_surface(20000)
    crowd = crowd[crowd[:, 1] > 30.0]  # the +y end, sampled again much more finely
    pts = np.vstack([slab, crowd])
    tilt = math.radians(35.0)  # the camera's optical axis turned about table x, looking at the box from +y
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(tilt), -math.sin(tilt)], [0.0, math.sin(tilt), math.cos(tilt)]])
    R = rx @ np.diag([1.0, -1.0, -1.0])  # model = table axes, seen straight down (OpenCV axes), then tilted
    t = np.array([0.0, 0.0, 600.0])
    seen = pts[visible_from_camera(R, t, pts)]
    cam = -R.T @ t  # the camera centre in the model frame
    on_face = np.isclose(np.abs(seen), half, atol=1e-6)  # which faces each seen point lies on
    facing = ((on_face * np.sign(seen)) * np.sign(cam)).max(axis=1) > 0  # on a face whose normal points at it
    grazing = on_face[:, 0]  # the +-x faces lie along the line of sight (the camera is over x = 0)
    assert cam[2] > 0 and cam[1] > 0 and len(seen) > 100
    assert np.mean(facing | grazing) > 0.95  # the rest: cells the 6000 samples left without a front point
    assert np.mean(seen[:, 2] > 14.999) > 0.5 and np.mean(np.isclose(seen[:, 1] * np.sign(cam[1]), 50.0)) > 0.05
    # the crowded end: its share of the seen points is what it has without the extra samples, not theirs (> 60 %)
    alone = slab[visible_from_camera(R, t, slab)]
    assert np.mean(pts[:, 1] > 30.0) > 0.6
    assert np.mean(seen[:, 1] > 30.0) == pytest.approx(np.mean(alone[:, 1] > 30.0), abs=0.06)


def test_along_the_jaws_the_grasp_goes_to_the_median_of_what_the_camera_sees():
    """A tall block and a flat plate joined along the jaws, their surfaces sampled as sparsely as a model's
    points (~0.3 per mm^2): the tall block's sides and underside carry most samples, but seen from above each
    part counts by its area, so the grasp point along the jaws is the seen top's median (the mask grasp takes
    it from the depth image), not the samples'."""
    from clon.robot import pose_grasp

    tall = _slab_surface(2800, half=(20.0, 25.0, 15.0)) + [0.0, -25.0, 0.0]  # y -50..0, 30 mm tall
    plate = _slab_surface(720, half=(20.0, 15.0, 1.0), seed=1) + [0.0, 15.0, -14.0]  # y 0..30, 2 mm on the table
    R, t = pose_on_table(0.0)
    g = pose_grasp.plan_pose_grasp(R, t, np.vstack([tall, plate]), CAM_R, CAM_T)
    # seen from above: 50 mm of block top and 30 mm of plate, the median at model y = -10 mm (table 0.090)
    assert g.close_yaw_deg == pytest.approx(0.0, abs=1.01)
    assert g.centre_table[1] == pytest.approx(0.090, abs=2.5e-3)
