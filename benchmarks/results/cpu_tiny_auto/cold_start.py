"""Cold start: bundle open -> first detection, each condition in a fresh process sharing one CLON_CACHE.

    python benchmarks/results/cpu_tiny_auto/cold_start.py --bundle B.clon --out benchmarks/results/cpu_tiny_auto/cold_start

Conditions, in order (the cache starts empty): ``auto-first-use`` (--engine auto: the gate runs, OpenVINO
compiles), ``auto-cached`` (decision and OpenVINO's compiled blobs cached), ``onnxruntime`` (no gate).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(bundle: str, engine: str) -> dict:
    import numpy as np

    t0 = time.perf_counter()
    from clon.artifacts.bundle import read_bundle
    from clon.runtime.detector import Detector, DetectorConfig
    from clon.runtime.engine_choice import choose, session_options

    b = read_bundle(bundle)
    t_open = time.perf_counter()
    choice = choose(b, engine, "auto", 2, log=lambda m: None)
    t_gate = time.perf_counter()
    det = Detector.from_bundle(b, DetectorConfig(kept_per_prompt=5),
                               session_options=session_options(choice, 2))
    det.log = lambda m: None
    t_sessions = time.perf_counter()
    rgb = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    det(rgb)
    t_det = time.perf_counter()
    return {"engine": choice["name"], "gate": choice["gate"], "from_cache": choice.get("from_cache"),
            "imports_and_open_s": t_open - t0, "engine_choice_s": t_gate - t_open, "sessions_s": t_sessions - t_gate,
            "first_detection_s": t_det - t_sessions, "open_to_first_detection_s": t_det - t0}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--child", default=None)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.bundle, args.child)))
        return 0
    with tempfile.TemporaryDirectory(prefix="clon-cold-") as cache:
        env = {**os.environ, "CLON_CACHE": cache}
        runs = {}
        for name, engine in (("auto-first-use", "auto"), ("auto-cached", "auto"), ("onnxruntime", "onnxruntime")):
            res = subprocess.run([sys.executable, __file__, "--bundle", args.bundle, "--out", args.out, "--child", engine],
                                 env=env, capture_output=True, text=True, check=True)
            runs[name] = json.loads(res.stdout.strip().splitlines()[-1])
    rec = {"bundle": args.bundle, "runs": runs,
           "loadavg": os.getloadavg(), "command": " ".join(["python", *sys.argv])}
    Path(args.out + ".json").write_text(json.dumps(rec, indent=1))
    lines = ["# Cold start: bundle open -> first detection (tiny random bundle, 2 threads, shared 2-core CPU)", "",
             f"Command: `{rec['command']}`; load average at the end {', '.join(f'{x:.1f}' for x in rec['loadavg'])}.", "",
             "| condition | engine | gate | open (s) | engine choice (s) | sessions (s) | first detection (s) | open -> first detection (s) |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for name, r in runs.items():
        lines.append(f"| {name} | {r['engine']} | {r['gate']}{' (cached)' if r['from_cache'] else ''} | {r['imports_and_open_s']:.2f} | "
                     f"{r['engine_choice_s']:.2f} | {r['sessions_s']:.2f} | {r['first_detection_s']:.2f} | "
                     f"{r['open_to_first_detection_s']:.2f} |")
    lines += ["", "OpenVINO's model cache (CACHE_DIR) is off: see runtime/openvino_engine.py for why (it aborted the "
              "engine gate's process with OpenVINO 2026.5)."]
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
