"""S_sem drift of reduced-precision descriptor graphs over the oracle proposals of a dataset.

Each bundle scores with its OWN template descriptors (computed at export with its own graph) and its own
descriptor graph, exactly as the detector does. For every target image the proposals are the oracle ones
(rendered GT visible masks + distractors, ``BopGtProposals``); per proposal the query class descriptor's
cosine to fp32 and the full S_sem [N, C] matrix (``scoring.semantic_scores``, the detector's top-k) are
compared with the fp32 bundle's; also how often the S_sem argmax object changes.

    python benchmarks/results/real_features/precision_drift.py --ref real_fp32.clon \
        --bundle fp16=real_fp16.clon --bundle int8=real_int8.clon --dataset D0 --out precision_drift.json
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
from clon.runtime.detector import Detector


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ref", required=True, help="fp32 bundle")
    ap.add_argument("--bundle", action="append", required=True, help="NAME=PATH, repeatable")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    src = BopGtProposals()
    dets = {"fp32": Detector.from_bundle(args.ref, proposal_source=src)}
    for b in args.bundle:
        name, path = b.split("=", 1)
        dets[name] = Detector.from_bundle(path, proposal_source=src)
    ref_ids = list(dets["fp32"].templates.obj_ids)
    for n, d in dets.items():
        assert list(d.templates.obj_ids) == ref_ids, n
    ds = BopDataset(args.dataset, "test")
    acc = {n: {"q_cos": [], "d_sem": [], "top_change": 0, "d_sem_true": []} for n in dets if n != "fp32"}
    n_props = n_images = 0
    for scene_id, im_id in ds.target_images("bop19"):
        rgb, _, _ = image_inputs(ds, scene_id, im_id)
        src.set_image(ds, scene_id, im_id)
        props = src(rgb)
        if not len(props.masks):
            continue
        n_images += 1
        n_props += len(props.masks)
        masks = props.masks.unpack()
        out = {}
        for n, d in dets.items():
            q_cls, _, _ = d.descriptor.describe(rgb, masks, props.boxes_xyxy)
            s_sem, _ = scoring.semantic_scores(q_cls, d.templates.cls, d.config.top_k_sem)
            out[n] = (np.asarray(q_cls, np.float64), np.asarray(s_sem, np.float64))
        q0, s0 = out["fp32"]
        for n, a in acc.items():
            q, s = out[n]
            cos = (q * q0).sum(1) / (np.linalg.norm(q, axis=1) * np.linalg.norm(q0, axis=1))
            a["q_cos"] += cos.tolist()
            a["d_sem"] += np.abs(s - s0).ravel().tolist()
            a["top_change"] += int((s.argmax(1) != s0.argmax(1)).sum())
    res = {"ref": args.ref, "bundles": dict(b.split("=", 1) for b in args.bundle), "dataset": args.dataset,
           "images": n_images, "proposals": n_props, "objects": len(ref_ids), "per_precision": {}}
    for n, a in acc.items():
        c, d = np.array(a["q_cos"]), np.array(a["d_sem"])
        res["per_precision"][n] = {
            "query_cls_cosine_min": float(c.min()), "query_cls_cosine_median": float(np.median(c)),
            "s_sem_abs_diff_max": float(d.max()), "s_sem_abs_diff_mean": float(d.mean()),
            "s_sem_pairs": int(d.size), "s_sem_argmax_changed": a["top_change"]}
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    Path(args.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
