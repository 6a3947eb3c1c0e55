"""The cue-weight study (shape of the paper's Table 3) with oracle proposals and a real descriptor.

Runs ``clon eval --oracle`` once per (bundle, weights, RGB / RGB-D, dataset) through the CLI, adds the
shuffled-id control (``shuffle_object_ids`` on a run's results, evaluated with ``clon eval --results``),
and writes weights_table.{md,json} and weights_table.png here. Every command and its wall time is recorded.

    python benchmarks/results/real_features/weights_study.py --real real.clon --rand rand.clon \
        --dataset D0 --dataset D1 --work /tmp/study
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from clon.artifacts import bop_results
from clon.artifacts.bundle import read_bundle
from clon.benchmarks.eval.oracle import shuffle_object_ids

HERE = Path(__file__).resolve().parent
# (label, --weights, modalities); geometry only has no RGB column (no depth -> no geometry cue)
SETTINGS = [
    ("semantic only (1, 0, 0)", "semantic", ("rgb", "rgbd")),
    ("appearance only (0, 1, 0)", "0,1,0", ("rgb", "rgbd")),
    ("geometry only (0, 0, 1)", "0,0,1", ("rgbd",)),
    ("equal (1/3, 1/3, 1/3)", "equal", ("rgb", "rgbd")),
    ("calibrated (ours)", "calibrated", ("rgb", "rgbd")),
]
CONTROL_SETTINGS = [("semantic only (1, 0, 0)", "semantic"), ("calibrated (ours)", "calibrated")]


def sh(cmd: list[str], log: list[dict]) -> float:
    t = time.perf_counter()
    r = subprocess.run(["nice", *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        sys.stderr.write(r.stdout[-3000:] + r.stderr[-3000:])
        raise SystemExit(f"failed: {' '.join(cmd)}")
    log.append({"cmd": " ".join(cmd), "wall_s": round(wall, 1)})
    print(f"[{wall:5.1f} s] {' '.join(cmd)}", flush=True)
    return wall


def scores(out: Path) -> dict:
    (f,) = out.glob("scores_*.json")
    d = json.loads(f.read_text())
    return {"bbox": d["bbox"]["ap"], "segm": d["segm"]["ap"], "n_dets": d["bbox"]["n_dets"],
            "per_object_bbox": d["bbox"]["per_object"]}


def bundle_cues(bundle: str) -> dict:
    m = read_bundle(bundle).manifest
    c = m.cues if hasattr(m, "cues") else None
    return {k: getattr(c, k) for k in ("s_dis", "e_app", "g_dis", "w_sem", "w_app", "w_geo") if hasattr(c, k)} if c else {}


class Runs:
    """The ``clon eval`` runs of the study through the CLI, each command and its wall time logged."""

    def __init__(self, work: Path):
        self.py = [os.path.relpath(sys.executable), "-m", "clon"]
        self.work = work
        self.log: list[dict] = []

    def eval_run(self, bundle, weights, mod, ds, tag) -> Path:
        out = self.work / tag / Path(ds).name
        cmd = self.py + ["eval", "--bundle", bundle, "--dataset", ds, "--oracle", "--weights", weights, "--out", str(out),
                         "--quiet", "--restart"] + (["--no-depth"] if mod == "rgb" else [])
        sh(cmd, self.log)
        return out

    def shuffled(self, run_out: Path, ds, tag) -> Path:
        """The run's results with the object ids shuffled, evaluated again: what AP is left without identity."""
        (res,) = run_out.glob("clon_*-test.json")
        recs = bop_results.read_results(res)
        ids = sorted({int(k) for k in json.loads((Path(ds) / "models" / "models_info.json").read_text())})
        out = self.work / tag / Path(ds).name
        out.mkdir(parents=True, exist_ok=True)
        shuf = out / "shuffled_D-test.json"
        bop_results.write_results(shuf, shuffle_object_ids(recs, ids, seed=0))
        sh(self.py + ["eval", "--dataset", ds, "--results", str(shuf), "--method", "shuffled", "--out", str(out), "--quiet"],
           self.log)
        return out


def study_rows(runs: Runs, real: str, rand: str, datasets: list[str]) -> list[dict]:
    """One row per (descriptor, weights): AP per dataset in RGB and RGB-D; the shuffled-id control rows last."""
    rows = []
    for group, bundle, settings in (("real MobileNetV2", real, [(l, w, m) for l, w, m in SETTINGS]),
                                    ("random MobileNetV2 (control)", rand,
                                     [(l, w, ("rgb", "rgbd")) for l, w in CONTROL_SETTINGS])):
        for label, weights, mods in settings:
            row = {"group": group, "setting": label, "weights": weights}
            for mod in ("rgb", "rgbd"):
                if mod not in mods:
                    continue
                per = []
                for ds in datasets:
                    tag = f"{'real' if bundle == real else 'rand'}_{weights.replace(',', '')}_{mod}"
                    o = runs.eval_run(bundle, weights, mod, ds, tag)
                    per.append(scores(o))
                    if bundle == real and weights in ("calibrated", "semantic"):
                        so = runs.shuffled(o, ds, tag + "_shuffled")
                        row.setdefault("shuffled", {}).setdefault(mod, []).append(scores(so))
                row[mod] = per
            rows.append(row)
    for r in list(rows):  # the shuffled-id control as its own rows
        if "shuffled" in r:
            rows.append({"group": "real MobileNetV2, ids shuffled (control)", "setting": r["setting"],
                         "weights": r["weights"], **r.pop("shuffled")})
    return rows


def table_markdown(res: dict) -> list[str]:
    """weights_table.md's lines from the study's JSON record."""
    def mean(xs, k):
        return sum(x[k] for x in xs) / len(xs)

    seeds = " / ".join(Path(d).name for d in res["datasets"])
    lines = ["# Cue weights with oracle proposals and the real MobileNetV2 descriptor (shape of Table 3)", "",
             "> **oracle proposals**: rendered GT visible masks + distractors replace SAM 3 (SAM 3 in the bundles is "
             "random and unused); the descriptor is the ImageNet MobileNetV2 unless the row says random.", "",
             f"AP at IoU 0.50:0.95, mean over the datasets ({seeds}: one `clon synth` seed each); per-dataset "
             "values in weights_table.json.", ""]
    for k, c in res["cues"].items():
        if c:
            lines.append(f"- {k} bundle: s_dis {c.get('s_dis', float('nan')):.3f}, e_app {c.get('e_app', float('nan')):.3f}, "
                         f"g_dis {c.get('g_dis', float('nan')):.3f} -> calibrated (w_sem, w_app, w_geo) = "
                         f"({c.get('w_sem', float('nan')):.3f}, {c.get('w_app', float('nan')):.3f}, {c.get('w_geo', float('nan')):.3f})")
    lines += ["", "| descriptor | weights | RGB AP det | RGB AP seg | RGB-D AP det | RGB-D AP seg |", "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        cells = []
        for mod in ("rgb", "rgbd"):
            cells += [f"{mean(r[mod], 'bbox'):.3f}", f"{mean(r[mod], 'segm'):.3f}"] if mod in r else ["-", "-"]
        lines.append(f"| {r['group']} | {r['setting']} | " + " | ".join(cells) + " |")
    return lines + ["", f"Total wall time of the {len(res['commands'])} commands: {res['total_wall_s']:.0f} s (2 shared CPU cores, nice)."]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--real", required=True, help="bundle with the real MobileNetV2 descriptor")
    ap.add_argument("--rand", required=True, help="bundle with the random-init MobileNetV2 descriptor (control)")
    ap.add_argument("--dataset", action="append", required=True, help="repeatable: one per synth seed")
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", default=str(HERE))
    args = ap.parse_args(argv)
    runs = Runs(Path(args.work))
    rows = study_rows(runs, args.real, args.rand, args.dataset)
    cues = {"real": bundle_cues(args.real), "rand": bundle_cues(args.rand)}
    res = {"datasets": args.dataset, "bundles": {"real": args.real, "rand": args.rand}, "cues": cues, "rows": rows,
           "commands": runs.log, "total_wall_s": round(sum(c["wall_s"] for c in runs.log), 1)}
    out = Path(args.out)
    (out / "weights_table.json").write_text(json.dumps(res, indent=1))
    lines = table_markdown(res)
    (out / "weights_table.md").write_text("\n".join(lines) + "\n")
    plot(rows, out / "weights_table.png")
    print("\n".join(lines))
    return 0


def plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    short = {"real MobileNetV2": "real", "random MobileNetV2 (control)": "random desc.",
             "real MobileNetV2, ids shuffled (control)": "ids shuffled"}
    labels = [f"{r['setting'].split(' (')[0]}\n{short.get(r['group'], r['group'])}" for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(8, len(rows) * 0.9), 4.2))
    for off, mod, name in ((-0.2, "rgb", "RGB"), (0.2, "rgbd", "RGB-D")):
        vals = [np.mean([p["bbox"] for p in r[mod]]) if mod in r else np.nan for r in rows]
        ax.bar(x + off, vals, 0.4, label=name)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=7)
    ax.set_ylabel("bbox AP (0.50:0.95)")
    ax.set_ylim(0, 1)
    ax.set_title("Oracle proposals, real MobileNetV2 descriptor: cue weights and controls", fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--replot"]:  # redraw the PNG from weights_table.json
        plot(json.loads((HERE / "weights_table.json").read_text())["rows"], HERE / "weights_table.png")
        raise SystemExit(0)
    raise SystemExit(main())
