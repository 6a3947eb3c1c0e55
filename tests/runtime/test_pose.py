"""runtime/pose.py on a hand-made scene: a 60 x 40 x 20 mm box whose depth image is z-buffered from dense
surface samples, so every expected pose is known exactly."""

from __future__ import annotations

import numpy as np
import pytest

from clon.runtime import pose

K = np.array([[570.0, 0.0, 320.0], [0.0, 570.0, 240.0], [0.0, 0.0, 1.0]])
HW = (480, 640)
SIZE = np.array([60.0, 40.0, 20.0])
DIAMETER = float(np.linalg.norm(SIZE))


def box_surface(n: int, seed: int, size: np.ndarray = SIZE) -> np.ndarray:
    """``n`` points uniformly on the surface of the box centred at the origin (area-weighted faces)."""
    rng = np.random.default_rng(seed)
    a, b, c = size
    areas = np.array([b * c, b * c, a * c, a * c, a * b, a * b])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * size
    axis, sign = face // 2, np.where(face % 2 == 0, -1.0, 1.0)
    p[np.arange(n), axis] = sign * size[axis] / 2
    return p


def render_depth(R: np.ndarray, t: np.ndarray, size: np.ndarray = SIZE) -> np.ndarray:
    """Depth (mm, 0 = background) of the box at (R, t): a z-buffer over 300k surface samples."""
    pc = box_surface(300_000, seed=1, size=size) @ R.T + t
    uv = np.rint(pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < HW[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < HW[0])
    depth = np.full(HW, np.inf)
    np.minimum.at(depth, (uv[ok, 1], uv[ok, 0]), pc[ok, 2])
    depth[~np.isfinite(depth)] = 0.0
    return depth


def rot(axis, deg) -> np.ndarray:
    return pose.rotation_about(np.asarray(axis, float), np.radians(deg))


R_GT = rot([0, 0, 1], 25.0) @ rot([1, 0, 0], 160.0)  # the 60 x 40 face towards the camera, turned in the image
T_GT = np.array([40.0, -30.0, 420.0])
MODEL = box_surface(2048, seed=2)
BOX_SYMS = [np.eye(3), rot([1, 0, 0], 180), rot([0, 1, 0], 180), rot([0, 0, 1], 180)]


@pytest.fixture(scope="module")
def scene():
    depth = render_depth(R_GT, T_GT)
    mask = depth > 0
    v, u = np.nonzero(mask)
    return depth, mask, np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)


def angle_deg(Ra, Rb) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def sym_error(R, t) -> float:
    """Max model-point distance (mm) to the GT pose, min over the box's symmetries (MSSD)."""
    pe = MODEL @ R.T + t
    return min(np.linalg.norm(pe - (MODEL @ (R_GT @ S).T + T_GT), axis=1).max() for S in BOX_SYMS)


def test_translation_from_depth_corrects_the_visible_surface_offset(scene):
    depth, mask, box = scene
    pts = pose.mask_depth_points(mask, depth, K, DIAMETER, box)
    raw = np.linalg.norm(pts.mean(axis=0) - T_GT)  # the front face: half the 20 mm thickness too close
    t = pose.translation_from_depth(R_GT, MODEL, pts, K, DIAMETER)
    assert raw > 8.0 and np.linalg.norm(t - T_GT) < raw / 4  # pixel vs surface sampling: ~1.5 mm left


def test_translation_from_box_size_without_depth(scene):
    _, _, box = scene
    t = pose.translation_from_box(R_GT, MODEL, box, K, DIAMETER)
    assert abs(t[2] - T_GT[2]) < 0.03 * T_GT[2] and np.linalg.norm(t[:2] - T_GT[:2]) < 3.0


def test_icp_converges_from_a_perturbed_pose_and_scores_its_fit(scene):
    depth, mask, _ = scene
    R0, t0 = rot([0.3, 1, 0.2], 5.0) @ R_GT, T_GT + [4.0, -3.0, 6.0]
    R, t, fit, it = pose.refine_icp(R0, t0, MODEL, depth, mask, K, DIAMETER)
    # sideways on a flat face only the edges pull (the point-to-point term): slow, but it gets there
    assert angle_deg(R, R_GT) < 0.5 and np.linalg.norm(t - T_GT) < 1.0 and fit > 0.85
    R, t, fit, it = pose.refine_icp(rot([0.3, 1, 0.2], 5.0) @ R_GT, T_GT, MODEL, depth, mask, K, DIAMETER)
    assert angle_deg(R, R_GT) < 0.2 and it < pose.ICP_ITERATIONS  # stopped by the convergence test, not the cap
    _, _, fit_off, it0 = pose.refine_icp(R_GT, T_GT + [0, 0, 15.0], MODEL, depth, mask, K, DIAMETER, iterations=0)
    assert it0 == 0 and fit_off < 0.2  # the fit score tells a 15 mm error from the truth


def test_estimate_pose_from_templates_coarse_then_refined(scene):
    depth, mask, box = scene
    # the template the descriptor picks: the GT's view (allocentric), off by 8 degrees and an in-plane spin
    # between the hypothesis grid's steps, among unrelated views
    allo = pose.ray_rotation(T_GT).T @ R_GT
    templates = np.array([rot([1, 1, 0], 70) @ allo, rot([0, 0, 1], 17) @ rot([1, 0, 0], 8) @ allo, rot([0, 1, 0], 120)])
    sims = np.array([0.2, 0.9, 0.1])
    coarse = pose.estimate_pose(mask, box, templates, sims, MODEL, DIAMETER, K, depth, refine=False, top_k=3)
    refined = pose.estimate_pose(mask, box, templates, sims, MODEL, DIAMETER, K, depth, refine=True, top_k=3)
    assert coarse.source == "coarse" and refined.source == "refined" and 0 < refined.score <= 1
    assert sym_error(coarse.R, coarse.t_mm) < 0.25 * DIAMETER
    assert sym_error(refined.R, refined.t_mm) < 0.02 * DIAMETER < sym_error(coarse.R, coarse.t_mm)
    np.testing.assert_allclose(refined.R @ refined.R.T, np.eye(3), atol=1e-9)
    rgb = pose.estimate_pose(mask, box, templates, sims, MODEL, DIAMETER, K, None)
    assert rgb.source == "box" and abs(rgb.t_mm[2] - T_GT[2]) < 0.1 * T_GT[2]


def test_ray_rotation_and_empty_mask():
    d = np.array([0.3, -0.2, 1.0])
    np.testing.assert_allclose(pose.ray_rotation(d) @ [0, 0, 1], d / np.linalg.norm(d), atol=1e-12)
    empty = np.zeros(HW, bool)
    assert pose.estimate_pose(empty, np.zeros(4), np.eye(3)[None], np.ones(1), MODEL, DIAMETER, K, None) is None


def test_points_behind_the_camera_or_not_finite_are_never_visible():
    pts = np.array([[0.0, 0.0, 400.0], [0.0, 0.0, -50.0], [np.nan, 0.0, 400.0], [1e9, 0.0, 1e-3], [5.0, 0.0, 420.0]])
    assert pose.visible_mask(pts, K, 4.0, 5.0).tolist() == [True, False, False, False, True]


def test_hostile_geometry_gives_a_finite_pose_or_none(scene):
    """An object larger than its distance (model points behind the camera), NaN and inf depth pixels: no
    crash inside a numba kernel, and whatever comes back is finite."""
    depth, mask, box = scene
    bad = depth.copy()
    bad[mask & (np.arange(HW[1])[None, :] % 3 == 0)] = np.nan
    bad[mask & (np.arange(HW[1])[None, :] % 7 == 0)] = np.inf
    for d, model, diam in ((bad, MODEL, DIAMETER), (depth * 0.01, MODEL * 50, DIAMETER * 50)):
        est = pose.estimate_pose(mask, box, R_GT[None], np.ones(1), model, diam, K, d)
        assert est is None or (np.all(np.isfinite(est.R)) and np.all(np.isfinite(est.t_mm)) and 0 <= est.score <= 1)


# A long flat block (a jenga brick's 150 x 50 x 30 mm) lying flat under an overhead camera 684 mm away: only
# the broad face and the camera-facing sides are seen. Standing on its 50 mm side with its top at the same
# depth, it shows a 150 x 30 face inside the mask: that pose puts its bottom 20 mm under the table.
FLAT = np.array([150.0, 50.0, 30.0])
FLAT_DIAMETER = float(np.linalg.norm(FLAT))
FLAT_MODEL = box_surface(2048, seed=2, size=FLAT)
FLAT_T = np.array([-48.0, -17.0, 684.0])
FACE_VIEWS = np.array([np.eye(3), rot([1, 0, 0], 90), rot([0, 1, 0], 90), rot([1, 0, 0], 180), rot([1, 0, 0], -90),
                       rot([0, 1, 0], -90)])  # each face towards the camera


def flat_scene(yaw_deg: float):
    R = rot([0, 0, 1], yaw_deg) @ rot([1, 0, 0], 180)  # the 30 mm axis along the view
    depth = render_depth(R, FLAT_T, FLAT)
    v, u = np.nonzero(depth > 0)
    return R, depth, depth > 0, np.array([u.min(), v.min(), u.max() + 1, v.max() + 1], float)


def test_the_silhouette_of_the_true_pose_matches_its_mask_better_than_a_narrower_face():
    """The mask and the splatted model are put on the grid by the same rule (any pixel / any point in a
    cell) in cells no finer than the points' spacing: the true pose's silhouette then matches its own mask
    and clearly beats the block stood on its side (with half a cell of mask to count, in cells finer than the
    spacing, they scored 0.78 and 0.67: too close to outweigh the depth agreement, which cannot see the part
    of the mask a narrower face leaves uncovered)."""
    R, depth, mask, box = flat_scene(40.0)
    sub = np.ascontiguousarray(FLAT_MODEL[:: len(FLAT_MODEL) // pose.COARSE_POINTS])
    cells, origin, cell = pose.mask_grid(mask, box, pose.silhouette_cell_px(sub, FLAT_DIAMETER, FLAT_T[2], K))
    on_side = R @ rot([1, 0, 0], 90)  # the 50 mm axis along the view, its top face at the true top's depth
    true_iou = pose.silhouette_iou(sub @ R.T + FLAT_T, cells, origin, cell, K)
    side_iou = pose.silhouette_iou(sub @ on_side.T + FLAT_T + [0, 0, 10.0], cells, origin, cell, K)
    assert true_iou > 0.85 and side_iou < true_iou - 0.2


@pytest.mark.parametrize("yaw_deg", [10.0, 40.0, 70.0, 100.0])
def test_a_flat_block_is_estimated_lying_flat_at_its_true_depth(yaw_deg):
    """Every face's view is a hypothesis, the descriptor ranks them all alike: the estimate must show the
    broad face to the camera, and its translation along the view (the table normal) within 2 mm of the
    truth (the block stood on its 50 mm side was 9.5 mm too deep, its bottom 20 mm under the table)."""
    R, depth, mask, box = flat_scene(yaw_deg)
    est = pose.estimate_pose(mask, box, FACE_VIEWS, np.ones(len(FACE_VIEWS)), FLAT_MODEL, FLAT_DIAMETER, K, depth,
                             top_k=len(FACE_VIEWS))
    assert est.source == "refined"
    assert np.argmax(np.abs(est.R.T @ [0.0, 0.0, 1.0])) == 2  # the 30 mm axis along the view
    assert abs(est.t_mm[2] - FLAT_T[2]) < 2.0 and np.linalg.norm(est.t_mm - FLAT_T) < 6.0


def test_the_scene_points_a_narrower_face_leaves_unexplained_count_against_it():
    """The block stood on its side with its top at the observed top's depth: nearly all its visible points
    agree with the depth (the model-to-scene term cannot tell it from the true pose), but the mask's depth
    points beside it stay unexplained; the true pose explains nearly all of them."""
    R, depth, mask, box = flat_scene(40.0)
    scene_pts = pose.scene_sample(pose.mask_depth_points(mask, depth, K, FLAT_DIAMETER, box))
    dense, radius = pose.explain_model(FLAT_MODEL, FLAT_DIAMETER)
    sub = np.ascontiguousarray(FLAT_MODEL[:: len(FLAT_MODEL) // pose.COARSE_POINTS])
    cell = pose.point_spacing_px(sub, FLAT_DIAMETER, FLAT_T[2], K)
    on_side = R @ rot([1, 0, 0], 90)
    side = sub @ on_side.T + FLAT_T + [0, 0, 10.0]
    assert len(scene_pts) <= pose.SCENE_POINTS + 16
    assert radius == pytest.approx(pose.point_spacing_mm(dense, FLAT_DIAMETER))
    assert pose.depth_agreement(side, depth, K, cell, pose.DEPTH_AGREE_REL * FLAT_DIAMETER) > 0.9  # its top on the top
    assert pose.scene_explained(dense @ R.T + FLAT_T, scene_pts, K, radius) > 0.97
    assert pose.scene_explained(dense @ on_side.T + FLAT_T + [0, 0, 10.0], scene_pts, K, radius) < 0.8
    assert pose.scene_explained(dense @ R.T + FLAT_T + [0, 0, 2 * radius], scene_pts, K, radius) < 0.05  # too deep
    assert pose.scene_explained(dense @ R.T + FLAT_T, np.zeros((0, 3)), K, radius) == 0.0
