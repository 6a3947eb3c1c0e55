"""benchmarks/sim_pick.py: seeded scenes, the success/failure tally and its report (no physics here)."""

import math

from clon.benchmarks.sim_pick import MIN_PLACE_GAP_M, PLACE_XY, TARGET_BOX, markdown, random_scenes, summarize


def test_scenes_are_seeded_inside_the_box_and_away_from_the_place_point():
    a, b = random_scenes(25, seed=3), random_scenes(25, seed=3)
    assert a == b and a != random_scenes(25, seed=4)
    for sc in a:
        x, y = sc["target_xy"]
        assert TARGET_BOX[0][0] <= x <= TARGET_BOX[0][1] and TARGET_BOX[1][0] <= y <= TARGET_BOX[1][1]
        assert math.hypot(x - PLACE_XY[0], y - PLACE_XY[1]) >= MIN_PLACE_GAP_M - 1e-4


def _row(success, cause="", lift=0.08, err=0.01):
    return {"success": success, "cause": cause, "detail": "d", "lift_m": lift, "place_error_m": err,
            "truth_xy": (0.2, 0.2), "detected_xy": (0.2, 0.2), "yaw_deg": 0.0}


def test_the_summary_counts_successes_and_failure_causes():
    rows = [_row(True), _row(True, lift=0.06, err=0.004), _row(False, "IK out of reach", 0.0, None),
            _row(False, "not lifted (missed or slipped)", 0.001, 0.12), _row(False, "IK out of reach", 0.0, None)]
    s = summarize(rows)
    assert s["successes"] == 2 and s["success_rate"] == 0.4
    assert s["failure_causes"] == {"IK out of reach": 2, "not lifted (missed or slipped)": 1}
    assert s["lift_m_of_successes"]["min"] == 0.06 and s["place_error_m_of_successes"]["max"] == 0.01
    md = markdown(s, rows, {"object": "duck", "seed": 0, "place_xy": PLACE_XY, "detector": "oracle", "wall_s": 1.0, "box": ((0.0, 0.4), (0.0, 0.3)),
                            "host": "test", "command": "x"})
    assert "2/5 = 40 %" in md and "IK out of reach: 2" in md and md.count("\n| ") == 6  # the header and one row per scene
