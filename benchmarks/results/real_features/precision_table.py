"""Precision table: fp32 vs fp16 vs int8 MobileNetV2 descriptor graphs on rendered scenes.

Per bundle: the manifest's ``precision_gate`` (template cls/patch cosine to fp32), then
``clon eval --bundle B --dataset D --oracle --weights W --out O [--no-depth]`` for W = semantic and
calibrated, RGB and RGB-D (each command and its wall time recorded), ΔAP vs the fp32 bundle; the S_sem
drift comes from precision_drift.py's JSON (``--drift``), refusal records from int8_conv_export.py
(``--record NAME=JSON``). Writes precision_table.json and precision_table.md here.

    python benchmarks/results/real_features/precision_table.py --dataset D0 --work W \
        --bundle fp32=real_fp32.clon --bundle fp16=real_fp16.clon --bundle int8=real_int8.clon \
        --drift precision_drift.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from clon.artifacts.bundle import read_bundle

HERE = Path(__file__).resolve().parent
RUNS = [("semantic", "rgb"), ("semantic", "rgbd"), ("calibrated", "rgb"), ("calibrated", "rgbd")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--bundle", action="append", required=True, help="NAME=PATH; the first must be fp32")
    ap.add_argument("--drift", help="precision_drift.py JSON")
    ap.add_argument("--record", action="append", default=[], help="NAME=JSON from int8_conv_export.py")
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)

    py = [os.path.relpath(sys.executable), "-m", "clon"]
    log, rows = [], {}
    for spec in args.bundle:
        name, path = spec.split("=", 1)
        m = read_bundle(path).raw_manifest
        row = {"bundle": path, "precision": m.get("precision"), "precision_gate": m.get("precision_gate"),
               "cues": m.get("cues"), "ap": {}}
        for w, mod in RUNS:
            out = Path(args.work) / name / f"{w}_{mod}"
            cmd = py + ["eval", "--bundle", path, "--dataset", args.dataset, "--oracle", "--weights", w, "--out", str(out),
                        "--quiet", "--restart"] + (["--no-depth"] if mod == "rgb" else [])
            t = time.perf_counter()
            r = subprocess.run(["nice", *cmd], capture_output=True, text=True)
            wall = round(time.perf_counter() - t, 1)
            if r.returncode:
                sys.stderr.write(r.stdout[-2000:] + r.stderr[-2000:])
                raise SystemExit(f"failed: {' '.join(cmd)}")
            log.append({"cmd": " ".join(cmd), "wall_s": wall})
            print(f"[{wall:5.1f} s] {' '.join(cmd)}", flush=True)
            (f,) = out.glob("scores_*.json")
            d = json.loads(f.read_text())
            row["ap"][f"{w}_{mod}"] = {"bbox": d["bbox"]["ap"], "segm": d["segm"]["ap"], "n_dets": d["bbox"]["n_dets"]}
        rows[name] = row
    ref = next(iter(rows.values()))["ap"]
    for row in rows.values():
        row["delta_ap"] = {k: {t: v[t] - ref[k][t] for t in ("bbox", "segm")} for k, v in row["ap"].items()}
        row["max_abs_delta_ap"] = max(abs(x) for d in row["delta_ap"].values() for x in d.values())
    res = {"dataset": args.dataset, "rows": rows, "commands": log, "total_wall_s": round(sum(c["wall_s"] for c in log), 1)}
    if args.drift:
        res["drift"] = json.loads(Path(args.drift).read_text())
    for spec in args.record:
        name, p = spec.split("=", 1)
        res.setdefault("export_records", {})[name] = json.loads(Path(p).read_text())
    Path(args.out, "precision_table.json").write_text(json.dumps(res, indent=1))
    for name, row in rows.items():
        g = row["precision_gate"] or {}
        ap_ = " ".join(f"{k} {v['bbox']:.3f}/{v['segm']:.3f}" for k, v in row["ap"].items())
        print(f"{name}: gate cls {g.get('cls_min', 1):.4f}/{g.get('cls_median', 1):.4f} | {ap_} | max|dAP| {row['max_abs_delta_ap']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
