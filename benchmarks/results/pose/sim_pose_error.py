"""The pose ``runtime/pose.estimate_pose`` finds on MuJoCo's ground-truth mask and depth (as
``robot/sim/oracle_pose.py`` runs it for ``sim_pick --oracle-pose estimated``) against the simulator's true
pose of the same frame, split into rotation and translation (camera axes and the table normal), the model
axis the estimate stands on, and the posed model's lowest point against the true one (the table).

The true pose is MuJoCo's, of the geom as it compiled the mesh (``MujocoTableScene.true_pose_cam``); the
estimate is in the set's BOP model frame (``models/obj_XXXXXX.ply``, mm). The two frames differ by the mesh
loader's up-axis turn and box centring (``object_mesh.load_mesh_body``) and by MuJoCo's own re-centring of
the mesh: that map is fitted (Kabsch) between the loader's vertices and MuJoCo's compiled ones, which keep
their count and order; its residual is reported.

    python benchmarks/results/pose/sim_pose_error.py --objects SET --up duck=+y --object jenga --scenes 10 \
        --out benchmarks/results/pose/sim_pose_error_jenga.json [--before OLD_POSE.py]

``--before`` also runs another copy of runtime/pose.py (e.g. ``git show REV:runtime/pose.py > OLD_POSE.py``)
on the same frames: the rows get a ``before`` entry.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np


def kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising |R a + t - b| over corresponding rows."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, cb - R @ ca


def angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def bop_to_geom(scene) -> tuple[np.ndarray, np.ndarray, float]:
    """(R, t mm, residual mm) taking BOP model points (mm) into the compiled geom's frame (mm)."""
    from clon.robot.sim.object_mesh import up_rotation

    m = scene.model
    mesh = m.geom_dataid[m.geom(scene.geom).id]
    compiled = np.asarray(m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]], float)
    loader = scene.mesh.vertices  # m: up-axis turned, box-centred
    Rg, tg = kabsch(loader, compiled)
    residual = float(np.abs(loader @ Rg.T + tg - compiled).max()) * 1000.0
    # the loader's centre (m) in the BOP frame's turned coordinates: recovered from one vertex pair
    import trimesh

    from clon.robot.sim.mujoco_scene import mesh_path

    bop = np.asarray(trimesh.load(mesh_path(scene.obj.mesh), force="mesh", process=True).vertices, float) * scene.obj.scale
    up = up_rotation(scene.obj.up)
    centre = (bop @ up.T - loader).mean(0)
    return Rg @ up, (tg - Rg @ centre) * 1000.0, residual


def settled(scene, sim, target_xy, yaw_deg):
    from clon.robot.sim import pick as sim_pick

    xyz, quat = scene.object_pose_for(target_xy, yaw_deg)
    sim.place_block(xyz, quat)
    sim.step_for(sim_pick.SETTLE_S)
    _, depth, mask = scene.render(sim.data)
    return depth, mask


def scene_row(name, objects, estimator, cal, sc, modules) -> dict:
    from clon.robot.sim import pick as sim_pick
    from clon.robot.sim import oracle_pose
    from clon.robot.sim.mujoco_scene import CAMERA_NAME, MujocoTableScene
    from clon.robot.sim.physics import PhysicsSimBus

    scene = MujocoTableScene(name, objects=objects)
    sim = PhysicsSimBus(cal, packet_dt=sim_pick.PACKET_DT_S, model=scene.model, object_joint=scene.joint,
                        start_deg=sim_pick.REST_POSE_DEG)
    try:
        depth, mask = settled(scene, sim, sc["target_xy"], sc["yaw_deg"])
        Rc, tc = scene.true_pose_cam(sim.data)
        Rb, tb, residual = bop_to_geom(scene)
        R_true, t_true = Rc @ Rb, Rc @ tb + tc
        up = np.diag([1.0, -1.0, -1.0]) @ np.asarray(sim.data.cam_xmat[scene.model.camera(CAMERA_NAME).id]).reshape(3, 3).T[:, 2]
        ests = {}
        for label, mod in modules.items():
            oracle_pose.runtime_pose = mod
            ests[label] = estimator(mask, depth, scene.intrinsics())
    finally:
        sim.stop()
        scene.close()
    row = {"target_xy": sc["target_xy"], "yaw_deg": sc["yaw_deg"], "frame_map_residual_mm": residual,
           "up_axis_true": int(np.argmax(np.abs(R_true.T @ up)))}
    pts = estimator.points_mm
    low = lambda R_, t_: float(((pts @ R_.T + t_) @ up).min())  # noqa: E731
    for label, est in ests.items():
        R, t = np.asarray(est["R"]).reshape(3, 3), np.asarray(est["t"])
        dt = t - t_true
        row[label] = {"rot_err_deg": angle_deg(R @ R_true.T), "dt_cam_mm": dt.tolist(), "dt_up_mm": float(dt @ up),
                      "up_axis_est": int(np.argmax(np.abs(R.T @ up))),
                      "lowest_est_minus_true_mm": low(R, t) - low(R_true, t_true), "source": est["source"]}
    return row


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--objects", required=True)
    ap.add_argument("--object", required=True)
    ap.add_argument("--up", action="append", default=[])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from clon.runtime import pose

    modules = {"after": pose}
    if a.before:
        name = Path(a.before).stem  # numba's on-disk cache of the file refers to its module by this name
        spec = importlib.util.spec_from_file_location(name, a.before)
        modules["before"] = importlib.util.module_from_spec(spec)
        sys.modules[name] = modules["before"]  # dataclasses look their module up
        spec.loader.exec_module(modules["before"])
    from clon.benchmarks.sim_pick import TARGET_BOX, _up_arg, _up_axes, random_scenes
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.sim.mujoco_scene import objects_from_set
    from clon.robot.sim.oracle_pose import EstimatedOraclePose

    objects = objects_from_set(a.objects, *_up_axes([_up_arg(u) for u in a.up]))
    estimator, cal = EstimatedOraclePose(a.objects, a.object), default_calibration()
    rows = [scene_row(a.object, objects, estimator, cal, sc, modules)
            for sc in random_scenes(a.scenes, a.seed, box=TARGET_BOX)]
    doc = {"object": a.object, "scenes": a.scenes, "seed": a.seed, "before": a.before, "summary": {}, "rows": rows,
           "command": "python benchmarks/results/pose/sim_pose_error.py " + " ".join(sys.argv[1:])}
    for label in modules:
        e = [r[label] for r in rows]
        doc["summary"][label] = {"wrong_face": sum(x["up_axis_est"] != r["up_axis_true"] for x, r in zip(e, rows)),
                                 "lowest_off_over_5mm": sum(abs(x["lowest_est_minus_true_mm"]) > 5 for x in e),
                                 "median_dt_up_mm": float(np.median([x["dt_up_mm"] for x in e])),
                                 "median_lowest_est_minus_true_mm": float(np.median([x["lowest_est_minus_true_mm"] for x in e]))}
        for i, (x, r) in enumerate(zip(e, rows)):
            print(f"{label} [{i}] up axis est {x['up_axis_est']} true {r['up_axis_true']}  rot {x['rot_err_deg']:6.1f} deg  "
                  f"dt cam {np.round(x['dt_cam_mm'], 1)} mm  dt.up {x['dt_up_mm']:5.1f}  lowest est-true "
                  f"{x['lowest_est_minus_true_mm']:6.1f} mm")
        print(f"{a.object} {label}: {doc['summary'][label]}")
    Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
