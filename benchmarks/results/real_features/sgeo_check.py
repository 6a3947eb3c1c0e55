"""Direct S_geo check on rendered scenes with known poses: does S_geo favour the wrong object?

For every GT instance (visib_fract >= 0.1, the evaluator's ignore threshold) the proposal is its rendered
visible mask, exactly as the oracle source gives it, and S_geo[k] = IoU(mask box, box of object k's model
points posed with (R, t)) is computed for every object k of the bundle, three ways:

- ``runtime``: what the detector computes: R = object k's best template by S_sem (this bundle's descriptor),
  t = the mask's depth centroid;
- ``best R``: R = the template of object k that maximises S_geo (every object gets its most favourable view),
  t = the depth centroid: the geometry cue's own ceiling, independent of the descriptor;
- ``GT pose`` (true object only): the GT (R, t): the IoU of the posed model's box with the visible mask box.

It reports how often the true object's S_geo is below the best other object's, the mean margin, whether the
winner is larger than the true object (diameter), and the split by visible fraction.

    python benchmarks/results/real_features/sgeo_check.py --bundle real.clon --dataset D --out sgeo.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from clon.artifacts.bop_dataset import BopDataset
from clon.benchmarks.eval.oracle import BopGtProposals
from clon.runtime import scoring
from clon.runtime.batch import image_inputs
from clon.runtime.descriptors import mask_boxes
from clon.runtime.detector import Detector


def _stats(true_s: np.ndarray, other_s: np.ndarray, true_diam: np.ndarray, win_diam: np.ndarray) -> dict:
    wrong = other_s > true_s
    return {"n": int(len(true_s)), "wrong_wins": int(wrong.sum()),
            "wrong_frac": float(wrong.mean()) if len(true_s) else float("nan"),
            "true_mean": float(true_s.mean()) if len(true_s) else float("nan"),
            "best_other_mean": float(other_s.mean()) if len(true_s) else float("nan"),
            "margin_mean": float((true_s - other_s).mean()) if len(true_s) else float("nan"),
            "winner_larger_frac": float((win_diam[wrong] > true_diam[wrong]).mean()) if wrong.any() else float("nan")}


def image_rows(det: Detector, ds: BopDataset, root: str, scene_id: int, im_id: int, col: dict[int, int]) -> list[dict]:
    """One row per GT instance of the image (visible fraction >= 0.1, >= 16 visible pixels): S_sem and the three
    S_geo of the true object and of the best other object."""
    tb = det.templates
    rgb, depth, K = image_inputs(ds, scene_id, im_id)
    hw = rgb.shape[:2]
    gts = ds.gt(scene_id, im_id)
    keep = [gi for gi, g in enumerate(gts) if (g.visib_fract or 0) >= 0.1]
    masks = np.stack([ds.load_mask(scene_id, im_id, gi, visib=True) for gi in keep]) if keep else None
    if masks is None:
        return []
    keep = [gi for gi, m in zip(keep, masks) if m.sum() >= 16]
    masks = np.stack([ds.load_mask(scene_id, im_id, gi, visib=True) for gi in keep])
    boxes = mask_boxes(masks)
    q_cls, _, _ = det.descriptor.describe(rgb, masks, boxes)
    s_sem, best = scoring.semantic_scores(q_cls, tb.cls, det.config.top_k_sem)
    t_mm, ok = scoring.depth_centroids(masks, depth, K)
    g_rt = scoring.geometric_scores(boxes, t_mm, ok, best, tb.R, tb.model_points_mm, K, hw)
    n_obj, n_view = tb.R.shape[:2]
    g_best = np.zeros_like(g_rt)
    for v in range(n_view):  # every object at each of its template views; keep the best
        g_best = np.maximum(g_best, scoring.geometric_scores(
            boxes, t_mm, ok, np.full((len(keep), n_obj), v), tb.R, tb.model_points_mm, K, hw))
    rows = []
    for j, gi in enumerate(keep):
        g = gts[gi]
        c = col[int(g.obj_id)]
        pts = tb.model_points_mm[c].astype(np.float64) @ np.asarray(g.R).T + np.asarray(g.t_mm)
        pb = scoring.project_box(pts, K, hw)
        others = [k for k in range(n_obj) if k != c]
        rows.append({
            "dataset": str(root), "scene_id": scene_id, "im_id": im_id, "gt_idx": gi, "obj_id": int(g.obj_id),
            "visib_fract": float(g.visib_fract), "depth_ok": bool(ok[j]),
            "s_sem_true": float(s_sem[j, c]), "s_sem_top_other": float(s_sem[j, others].max()),
            "runtime_true": float(g_rt[j, c]), "runtime_other": float(g_rt[j, others].max()),
            "runtime_winner": int(tb.obj_ids[others[int(np.argmax(g_rt[j, others]))]]),
            "bestR_true": float(g_best[j, c]), "bestR_other": float(g_best[j, others].max()),
            "bestR_winner": int(tb.obj_ids[others[int(np.argmax(g_best[j, others]))]]),
            "gt_pose_true": float(scoring.box_iou(pb, boxes[j])) if pb is not None else 0.0,
        })
    return rows


def summarise(rows: list[dict], diam: np.ndarray, col: dict[int, int]) -> dict:
    """summary / per_object / by_visib over the rows with a depth centroid, for the runtime and best-R S_geo."""
    r = [x for x in rows if x["depth_ok"]]
    true_d = np.array([diam[col[x["obj_id"]]] for x in r])
    out = {"summary": {}, "per_object": {}, "by_visib": {}}
    for mode in ("runtime", "bestR"):
        ts = np.array([x[f"{mode}_true"] for x in r])
        os_ = np.array([x[f"{mode}_other"] for x in r])
        wd = np.array([diam[col[x[f"{mode}_winner"]]] for x in r])
        out["summary"][mode] = _stats(ts, os_, true_d, wd)
        for o in sorted(set(x["obj_id"] for x in r)):
            sel = np.array([x["obj_id"] == o for x in r])
            out["per_object"].setdefault(str(o), {})[mode] = _stats(ts[sel], os_[sel], true_d[sel], wd[sel])
        vis = np.array([x["visib_fract"] for x in r])
        for name, sel in (("visib<0.9", vis < 0.9), ("visib>=0.9", vis >= 0.9)):
            out["by_visib"].setdefault(name, {})[mode] = _stats(ts[sel], os_[sel], true_d[sel], wd[sel])
    gp = np.array([x["gt_pose_true"] for x in r])
    out["summary"]["gt_pose_true_mean"] = float(gp.mean())
    ss = np.array([x["s_sem_true"] > x["s_sem_top_other"] for x in r])
    out["summary"]["s_sem_true_is_top_frac"] = float(ss.mean())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--dataset", action="append", required=True, help="repeatable")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    det = Detector.from_bundle(args.bundle, proposal_source=BopGtProposals())
    obj_ids = det.templates.obj_ids
    info = BopDataset(args.dataset[0], "test").models_info()
    diam = np.array([float(info[int(o)]["diameter"]) for o in obj_ids], np.float64)
    col = {int(o): i for i, o in enumerate(obj_ids)}
    rows = []
    for root in args.dataset:
        ds = BopDataset(root, "test")
        for scene_id, im_id in ds.target_images("bop19"):
            rows += image_rows(det, ds, root, scene_id, im_id, col)
    stats = summarise(rows, diam, col)
    out = {"bundle": args.bundle, "datasets": args.dataset, "n_instances": len(rows),
           "n_with_depth": sum(x["depth_ok"] for x in rows), "wall_s": None, **stats, "rows": rows}
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    Path(args.out).write_text(json.dumps(out, indent=1))
    print(json.dumps({k: out[k] for k in ("n_instances", "n_with_depth", "wall_s", "summary", "by_visib")}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
