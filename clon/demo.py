"""``clon demo``: the whole pipeline on the embedded sample objects, through the same CLI a user types.

onboard (pybullet_data meshes) -> export (tiny RANDOM-weight SAM 3 / DINOv3) -> synth (BOP scenes)
-> detect (torch-free runtime, overlays) -> eval (BOP AP) -> robot pick on the simulated SO-101.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

BANNER = (
    "RANDOM WEIGHTS: no model weights can be downloaded here, so this demo exports tiny random-weight "
    "SAM 3 and DINOv3 models. Its detections and AP mean nothing; the data path and the timings are real. "
    "Pass --sam3/--dinov3 checkpoints to `clon export` for real detections."
)


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="run the whole pipeline on the embedded sample objects (random-weight models)",
        description=__doc__ + "\n" + BANNER,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="demo", help="output folder (default: demo)")
    p.add_argument("--scenes", type=int, default=1, help="rendered scenes (default 1)")
    p.add_argument("--images-per-scene", type=int, default=2, help="views per scene (default 2)")
    p.add_argument("--skip-robot", action="store_true", help="skip the simulated SO-101 pick")
    p.set_defaults(func=run)


def _stage(title: str, argv: list[str]) -> None:
    from clon.cli import main

    print(f"\n=== {title}\n$ clon {' '.join(argv)}", flush=True)
    t = time.perf_counter()
    code = main(argv)
    if code != 0:
        raise SystemExit(f"clon demo: stage '{title}' failed with exit code {code}")
    print(f"--- {title}: {time.perf_counter() - t:.1f} s", flush=True)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    objects, bundle, scenes = out / "objects", out / "objects.clon", out / "scenes"
    print(BANNER, file=sys.stderr)
    t0 = time.perf_counter()
    _stage("onboard the sample objects", ["onboard", "--sample", "pybullet", "--out", str(objects)])
    _stage("export a bundle (tiny random weights)", ["export", str(objects), "--random-tiny", "--out", str(bundle)])
    _stage("inspect the bundle", ["bundle", "inspect", str(bundle)])
    _stage(
        "render BOP-format test scenes",
        ["synth", "--models", str(objects / "models"), "--out", str(scenes), "--scenes", str(args.scenes),
         "--images-per-scene", str(args.images_per_scene), "--seed", "0"],
    )
    _stage(
        "detect (torch-free runtime)",
        ["detect", "--bundle", str(bundle), str(scenes / "test"), "--out", str(out / "detections.json"), "--viz", str(out / "viz")],
    )
    _stage("evaluate (BOP AP)", ["eval", "--dataset", str(scenes), "--bundle", str(bundle), "--out", str(out / "eval")])
    if not args.skip_robot:
        _stage("pick on the simulated SO-101 (stand-in colour detector)", ["robot", "pick", "--sim", "--object", "box", "--place", "0.33", "0.10"])
    print(f"\nclon demo finished in {time.perf_counter() - t0:.0f} s; outputs in {out}/", flush=True)
    print(BANNER, file=sys.stderr)
    return 0
