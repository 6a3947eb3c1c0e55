"""Pick success rate of the closed-loop MuJoCo pick over seeded random scenes, with the failure causes.

    python -m clon.benchmarks.sim_pick --scenes 20 --seed 0 --object duck --out benchmarks/results/sim_pick/

Each scene stands the object at a random table point and yaw (uniform over ``TARGET_BOX`` and +-90 deg, at
least ``MIN_PLACE_GAP_M`` from the place point so it does not already stand there), then runs
``robot.sim.pick.run_sim_pick`` with the pick's default motion settings (those of `clon robot pick`):
rendered frame -> ArUco table calibration -> detection -> grasp from mask and depth -> IK -> FeetechBus ->
PhysicsSimBus. Detection is MuJoCo's ground-truth mask unless --bundle is given, and the report says which.
Writes ``<object>_seed<seed>.json`` (every scene) and ``<object>_seed<seed>.md`` (the summary).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

TARGET_BOX = ((0.08, 0.32), (0.10, 0.26))  # table x, y ranges (m) the objects are dropped in
YAW_RANGE_DEG = (-90.0, 90.0)
MIN_PLACE_GAP_M = 0.08
PLACE_XY = (0.30, 0.10)


def random_scenes(n: int, seed: int, place_xy=PLACE_XY, box=TARGET_BOX) -> list[dict]:
    """``n`` object poses {target_xy, yaw_deg} from a seeded generator (redrawn when too near the place point)."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        xy = (float(rng.uniform(*box[0])), float(rng.uniform(*box[1])))
        yaw = float(rng.uniform(*YAW_RANGE_DEG))
        if math.hypot(xy[0] - place_xy[0], xy[1] - place_xy[1]) >= MIN_PLACE_GAP_M:
            out.append({"target_xy": (round(xy[0], 4), round(xy[1], 4)), "yaw_deg": round(yaw, 1)})
    return out


def summarize(results: list[dict]) -> dict:
    n = len(results)
    ok = [r for r in results if r["success"]]
    lifts = [r["lift_m"] for r in ok]
    errs = [r["place_error_m"] for r in ok]
    return {
        "scenes": n,
        "successes": len(ok),
        "success_rate": len(ok) / n if n else 0.0,
        "failure_causes": dict(Counter(r["cause"] for r in results if not r["success"]).most_common()),
        "lift_m_of_successes": _stats(lifts),
        "place_error_m_of_successes": _stats(errs),
    }


def _stats(values: list[float]) -> dict:
    if not values:
        return {}
    v = np.asarray(values)
    return {"min": round(float(v.min()), 4), "median": round(float(np.median(v)), 4), "max": round(float(v.max()), 4)}


def markdown(summary: dict, results: list[dict], meta: dict) -> str:
    lines = [
        f"# Simulated pick: {meta['object']}, {summary['scenes']} scenes (seed {meta['seed']})",
        "",
        f"Detector: {meta['detector']}",
        "",
        f"Command: `{meta['command']}`  ",
        f"Success = lift >= 0.03 m and rest within 0.02 m of the place point {tuple(meta['place_xy'])} (table m). "
        f"Objects at table x {meta['box'][0]}, y {meta['box'][1]} m, yaw {YAW_RANGE_DEG} deg, >= {MIN_PLACE_GAP_M} m "
        f"from the place point. Wall time {meta['wall_s']:.0f} s on {meta['host']}.",
        "",
        f"**Success rate: {summary['successes']}/{summary['scenes']} = {summary['success_rate'] * 100:.0f} %**",
        "",
        "Failure causes: " + (", ".join(f"{k}: {v}" for k, v in summary["failure_causes"].items()) or "none"),
        "",
        f"Lift of the successes (m): {summary['lift_m_of_successes']}  ",
        f"Placement error of the successes (m): {summary['place_error_m_of_successes']}",
        "",
        "| # | target (table m) | yaw deg | detected | lift m | place err m | result |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(results):
        det = "-" if r["detected_xy"] is None else f"({r['detected_xy'][0]:.3f}, {r['detected_xy'][1]:.3f})"
        err = "-" if r["place_error_m"] is None else f"{r['place_error_m']:.4f}"
        verdict = "ok" if r["success"] else f"{r['cause']}: {r['detail'][:120]}"
        lines.append(f"| {i} | ({r['truth_xy'][0]:.3f}, {r['truth_xy'][1]:.3f}) | {r['yaw_deg']:.1f} | {det} | "
                     f"{r['lift_m']:.4f} | {err} | {verdict.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--object", default=None, help="the object to pick (default: duck, or with --objects every "
                   "object of the set)")
    p.add_argument("--objects", metavar="SET", help="an onboarded object set: its meshes (SET/models) go into the "
                   "scene and every object of it is benchmarked unless --object names one")
    p.add_argument("--density", type=float, default=500.0, help="kg/m^3 of the mesh objects (mass = density x volume)")
    p.add_argument("--up", default="+z", choices=("+x", "-x", "+y", "-y", "+z", "-z"),
                   help="the model axis of the set's meshes that points up (default +z, BOP)")
    det = p.add_mutually_exclusive_group()
    det.add_argument("--bundle", help="detect with the CLON runtime on this bundle (default: MuJoCo's ground-truth "
                     "mask); a bundle without SAM 3 gets the renderer's masks as proposals")
    det.add_argument("--toy-runtime", action="store_true",
                     help="detect with the CLON runtime on a toy bundle of the scene's objects (templates rendered "
                          "in MuJoCo, random-weight toy descriptor graph) fed the renderer's masks as proposals")
    p.add_argument("--out", default="benchmarks/results/sim_pick")
    p.add_argument("--area", type=float, nargs=4, metavar=("X0", "X1", "Y0", "Y1"),
                   help=f"table area (m) the objects are dropped in (default x {TARGET_BOX[0]}, y {TARGET_BOX[1]})")
    args = p.parse_args(argv)
    if not 1 <= args.scenes <= 1000:
        p.error(f"--scenes {args.scenes}: expected 1..1000")
    box = TARGET_BOX if args.area is None else ((args.area[0], args.area[1]), (args.area[2], args.area[3]))
    if not all(np.isfinite(args.area or [0.0])) or box[0][0] > box[0][1] or box[1][0] > box[1][1]:
        p.error(f"--area {args.area}: expected finite X0 <= X1 and Y0 <= Y1 (table m)")

    from clon.robot.sim.pick import ORACLE_LABEL

    detect = label = None
    frame: dict = {}
    bundle = args.bundle
    if args.toy_runtime:
        from clon.robot.sim.runtime import toy_sim_bundle

        work = Path(tempfile.mkdtemp(prefix="clon-sim-toy-"))
        bundle = str(toy_sim_bundle(work / "toy_sim.clon", work_dir=work))
    if bundle:
        from clon.robot.run_pick import sim_detection_source

        detect, label = sim_detection_source(bundle, frame)
    objects = None
    names = [args.object or "duck"]
    if args.objects:
        from clon.robot.sim.mujoco_scene import objects_from_set

        objects = objects_from_set(args.objects, args.up)
        names = [args.object] if args.object else list(objects)
    per_object = {}
    for name in names:
        per_object[name] = run_object(name, args, box, detect, label or ORACLE_LABEL, frame, objects, argv)
    if len(names) > 1:
        write_table(Path(args.out), per_object, args, argv)
    return 0


def run_object(name: str, args, box, detect, label: str, frame: dict, objects, argv) -> dict:
    """``args.scenes`` seeded scenes of one object: writes ``<object>_seed<seed>.json`` and ``.md``."""
    from clon.robot.motor_calibration import default_calibration
    from clon.robot.pick import PickConfig
    from clon.robot.sim.pick import run_sim_pick, summary_line

    cal = default_calibration()
    results = []
    t0 = time.monotonic()
    for i, sc in enumerate(random_scenes(args.scenes, args.seed, box=box)):
        res = run_sim_pick(name, sc["target_xy"], PLACE_XY, cal, PickConfig(), sc["yaw_deg"], detect, label,
                           frame_out=frame, objects=objects, density=args.density)
        row = res.to_json() | {"yaw_deg": sc["yaw_deg"]}
        results.append(row)
        print(f"[{name} {i + 1}/{args.scenes}] {sc} {summary_line(res)}" + (f" - {res.detail[:200]}" if res.cause else ""),
              flush=True)
    summary = summarize(results)
    meta = {"object": name, "seed": args.seed, "place_xy": PLACE_XY, "box": box, "detector": label,
            "object_set": args.objects, "density_kg_m3": args.density if objects else None, "up": args.up if objects else None,
            "wall_s": time.monotonic() - t0, "host": f"{platform.machine()} CPU, MuJoCo EGL render",
            "command": "python -m clon.benchmarks.sim_pick " + " ".join(sys.argv[1:] if argv is None else argv)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = (f"{name}_seed{args.seed}" + ("_set" if objects else "") + ("_area" if args.area else "")
            + ("_toy_runtime" if args.toy_runtime else "_bundle" if args.bundle else ""))
    (out / f"{stem}.json").write_text(json.dumps({"meta": meta, "summary": summary, "scenes": results}, indent=1))
    (out / f"{stem}.md").write_text(markdown(summary, results, meta))
    print(json.dumps(summary, indent=1))
    print(f"-> {out / stem}.json, .md")
    return {"summary": summary, "wall_s": meta["wall_s"], "detector": label, "file": f"{stem}.json"}


def set_table(per_object: dict, detector: str) -> list[str]:
    """The per-object success table, the detection (mask) source stated beside every rate."""
    lines = [f"Detection / mask source: {detector}", "",
             "| object | success | rate | mask source | failure causes | wall s |", "|---|---|---|---|---|---|"]
    for name, r in per_object.items():
        s = r["summary"]
        causes = ", ".join(f"{k}: {v}" for k, v in s["failure_causes"].items()) or "none"
        source = "ground-truth (oracle) mask" if detector.startswith("GROUND-TRUTH") else "CLON runtime"
        lines.append(f"| {name} | {s['successes']}/{s['scenes']} | {s['success_rate'] * 100:.0f} % | {source} | "
                     f"{causes} | {r['wall_s']:.0f} |")
    return lines


def write_table(out: Path, per_object: dict, args, argv) -> None:
    """``set_seed<seed>.json`` and ``.md``: success per object of the set."""
    command = "python -m clon.benchmarks.sim_pick " + " ".join(sys.argv[1:] if argv is None else argv)
    detector = next(iter(per_object.values()))["detector"]
    doc = {"command": command, "object_set": args.objects, "density_kg_m3": args.density, "up": args.up,
           "scenes_per_object": args.scenes, "seed": args.seed, "detector": detector, "objects": per_object}
    (out / f"set_seed{args.seed}.json").write_text(json.dumps(doc, indent=1))
    md = [f"# Simulated pick over an object set: {args.scenes} scenes per object (seed {args.seed})", "",
          f"Command: `{command}`  ", f"Meshes from {args.objects}/models ({args.up} up), density "
          f"{args.density:g} kg/m^3; success = lift >= 0.03 m and rest within 0.02 m of {PLACE_XY}.", "",
          *set_table(per_object, detector)]
    (out / f"set_seed{args.seed}.md").write_text("\n".join(md) + "\n")
    print("\n".join(set_table(per_object, detector)))


if __name__ == "__main__":
    sys.exit(main())
