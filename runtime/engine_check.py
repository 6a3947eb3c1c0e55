"""Gate an engine/compute choice (e.g. OpenVINO bf16) against onnxruntime fp32 on the same inputs.

The input is a scene of the bundle's own objects (``gate_scenes``: model points rendered at template
poses), not noise. Graph by graph, so errors do not compound and only two sessions of one graph are
alive at a time: the scene goes through fp32 vision, its features through both decoders, the fp32
decoder's top queries through both mask heads, crops of rendered templates through both descriptors
(cosine per template too). Then the whole pipeline runs on each engine and the final detections are
compared (same object, box IoU, score within tolerance). Per output: cosine and max error
relative to the fp32 output's range. On the decoder's scores: which queries each keeps at the score
threshold; a query kept by one and not the other is allowed only within ``SCORE_TOLERANCE`` of the
threshold (a score that close may flip under any rounding). A check that compared nothing (no query
passes the threshold on either side, as with random weights, or real ones on the synthetic frame) is
never a pass: the kept queries are then compared at a threshold calibrated on the fp32 scores to keep
``CALIBRATED_KEPT_PER_PROMPT`` per prompt (``runtime/threshold_calibration.py``, the rule of ``--kept-per-prompt``),
and the report says so.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from clon.errors import ClonError
from clon.runtime.config import SAM3_SCORE_THRESHOLD, TAU_MATCH, DetectorConfig
from clon.runtime.descriptors import mask_boxes
from clon.runtime.detector import Detector
from clon.runtime.gate_scenes import gate_scene, template_renders
from clon.runtime.preprocess import cnos_crop, preprocess
from clon.runtime.threshold_calibration import calibrated_threshold
from clon.runtime.proposals import query_scores
from clon.runtime.sessions import SessionOptions, bundle_session

MIN_COSINE = 0.999
MAX_ERR_OF_RANGE = 0.05
SCORE_TOLERANCE = 0.02
GATE_PROMPTS = 8  # prompts of the gate's whole-pipeline run (generic first, then the objects' phrases)
MIN_BOX_IOU = 0.9  # a detection of both engines: the same proposal, so nearly the same box
CALIBRATED_KEPT_PER_PROMPT = 5  # of SAM 3's 200 queries: enough to compare, few enough to sit in the score tail


def agreement(ref: np.ndarray, got: np.ndarray) -> dict:
    """Cosine and max |ref - got| / range(ref) of one output (range 0: relative to max |ref|, or absolute)."""
    a, b = np.asarray(ref, np.float64).ravel(), np.asarray(got, np.float64).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    cos = 1.0 if na == nb == 0 else float(a @ b / (na * nb)) if na and nb else 0.0
    scale = float(np.ptp(a)) or float(np.abs(a).max()) or 1.0
    return {"cosine": cos, "err_of_range": float(np.abs(a - b).max() / scale) if a.size else 0.0}


def _compare(name: str, reference, session, feeds: dict) -> tuple[dict, dict]:
    """The fp32 outputs of graph ``name`` on ``feeds`` (``reference(name, feeds)``: named, in output order)
    against ``session``'s, output by output."""
    ref = reference(name, feeds)
    got = dict(zip(ref, session.run(None, feeds)))
    per = {n: agreement(ref[n], got[n]) for n in ref}
    ok = all(v["cosine"] >= MIN_COSINE and v["err_of_range"] <= MAX_ERR_OF_RANGE for v in per.values())
    return ref, {"graph": name, "outputs": per, "outputs_ok": ok, "ok": ok, "got": got}


class Reference:
    """The gate's fp32 side on one scene: every graph's outputs and the reference pipeline's detections,
    computed on first use and shared by every candidate gated on the same scene and threshold, so gating
    k engines runs the (slowest) fp32 side once, not k times."""

    def __init__(self, bundle, ref_options: SessionOptions):
        self.bundle, self.options, self.key = bundle, ref_options, ()
        self.outputs, self.seconds, self.detections = {}, {}, None

    def __call__(self, graph: str, feeds: dict) -> dict:
        if graph not in self.outputs:
            s = bundle_session(self.bundle, graph, self.options)
            names = [o.name for o in s.get_outputs()]
            self.outputs[graph] = dict(zip(names, s.run(None, feeds)))
            if graph == "dinov3":  # a warm batch: the fp32 descriptor time
                t0 = time.perf_counter()
                s.run(None, feeds)
                self.seconds[graph] = time.perf_counter() - t0
        return self.outputs[graph]


def kept_agreement(ref_scores: np.ndarray, scores: np.ndarray, threshold: float) -> dict:
    keep_ref, keep = ref_scores > threshold, scores > threshold
    flipped = keep_ref != keep
    beyond = flipped & (np.abs(ref_scores - threshold) > SCORE_TOLERANCE)
    return {"threshold": float(threshold), "kept_fp32": int(keep_ref.sum()), "kept": int(keep.sum()),
            "flipped": int(flipped.sum()), "flipped_beyond_tolerance": int(beyond.sum()),
            "max_score_diff": float(np.abs(ref_scores - scores).max()), "compared": bool(keep_ref.any() or keep.any()),
            "ok": not beyond.any()}


def kept_check(ref_scores: np.ndarray, scores: np.ndarray, threshold: float) -> dict:
    """``kept_agreement`` at ``threshold``; where that compares nothing, also at the threshold that keeps
    ``CALIBRATED_KEPT_PER_PROMPT`` fp32 queries per prompt (``calibrated``). ``ok`` only when some
    comparison compared queries and every comparison made agrees."""
    k = kept_agreement(ref_scores, scores, threshold)
    if not k["compared"]:
        thr = calibrated_threshold(ref_scores, CALIBRATED_KEPT_PER_PROMPT)
        k["calibrated"] = {**kept_agreement(ref_scores, scores, thr), "kept_per_prompt": CALIBRATED_KEPT_PER_PROMPT}
    done = [c for c in (k, k.get("calibrated")) if c is not None and c["compared"]]
    return {**k, "ok": bool(done) and all(c["ok"] for c in done)}


def _sam3_graphs(reference, session, m, arrays, rgb: np.ndarray, threshold: float, prompts: int) -> tuple[list[dict], str]:
    """The three SAM 3 graphs on the gate scene, each fed the fp32 outputs of the graph before it."""
    out = []
    s = session("sam3_vision")
    provider = s.get_providers()[0]
    feats, r = _compare("sam3_vision", reference, s, {"pixel_values": preprocess(rgb, m.sam3)})
    out.append(r)
    del s
    n = min(prompts, len(arrays["prompt_features"]))
    tf, tm = arrays["prompt_features"][:n], arrays["prompt_mask"][:n].astype(np.int64)
    s = session("sam3_decoder")
    dec, r = _compare("sam3_decoder", reference, s, {"fpn_2": feats["fpn_2"], "pos_2": feats["pos_2"],
                                                     "text_features": tf, "text_mask": tm})
    ref_scores = query_scores(dec["pred_logits"], dec["presence_logits"])
    r["kept"] = kept_check(ref_scores, query_scores(r["got"]["pred_logits"], r["got"]["presence_logits"]), threshold)
    r["ok"] = r["ok"] and r["kept"]["ok"]
    out.append(r)
    del s
    top = np.argsort(-ref_scores, axis=1)[:, :2]
    queries = np.take_along_axis(dec["queries"], top[..., None], axis=1)
    _, r = _compare("sam3_mask", reference, session("sam3_mask"), {"fpn_0": feats["fpn_0"], "fpn_1": feats["fpn_1"],
                                                                   "memory": dec["memory"], "text_features": tf,
                                                                   "text_mask": tm, "queries": queries})
    out.append(r)
    return out, provider


def _descriptor_graph(reference, session, bundle, crops: int) -> tuple[dict, str]:
    """The descriptor on crops of ``crops`` templates rendered from the bundle's objects (the CNOS crop the
    runtime makes of a proposal); the class-token cosine of each template must pass too."""
    s = session("dinov3")
    prep = bundle.manifest.descriptor
    renders = [r for r in template_renders(bundle, crops) if r[3].any()]
    if not renders:
        raise ClonError(f"{bundle.path}: engine gate: no template of the bundle's objects renders into the gate image "
                        "(model points behind the camera or outside the view)")
    masks = np.stack([mk for _, _, _, mk in renders])
    boxes = mask_boxes(masks)
    x = np.stack([cnos_crop(rgb, mk, box, prep)[0] for (_, _, rgb, mk), box in zip(renders, boxes)])
    feeds = {s.get_inputs()[0].name: x}
    ref, r = _compare("dinov3", reference, s, feeds)
    per = [agreement(a, b)["cosine"] for a, b in zip(ref["cls_token"], r["got"]["cls_token"])]
    r["per_template"] = [{"object": int(o), "view": int(v), "cosine": c} for (o, v, _, _), c in zip(renders, per)]
    r["ok"] = r["ok"] and min(per) >= MIN_COSINE
    t0 = time.perf_counter()  # a warm batch: the engine's descriptor time
    s.run(None, feeds)
    r["seconds"], r["seconds_fp32"] = time.perf_counter() - t0, reference.seconds["dinov3"]
    return r, s.get_providers()[0]


def check_engine(bundle, options: SessionOptions, threshold: float = SAM3_SCORE_THRESHOLD, prompts: int = 8, crops: int = 8,
                 seed: int = 0, rgb: np.ndarray | None = None, detections: bool = True,
                 reference: Reference | None = None) -> dict:
    """Per-graph agreement of ``options`` with onnxruntime fp32 (same threads) on a scene of the bundle's
    own objects (``gate_scenes.gate_scene``; ``rgb`` replaces it), then the two engines' final detections.
    ``reference``: the fp32 side of an earlier check of the same bundle, reused where it was made on the
    same scene, threshold, prompts, crops and threads (else recomputed)."""
    ref_options = SessionOptions(threads=options.threads)
    m = bundle.manifest
    scene = gate_scene(bundle, seed=seed) if rgb is None else np.asarray(rgb)
    key = (getattr(bundle, "manifest_sha256", None), hashlib.sha256(scene.tobytes()).hexdigest(), scene.shape,
           float(threshold), prompts, crops, options.threads)
    if reference is None or reference.key not in ((), key):  # () : a fresh one, keyed by its first check
        reference = Reference(bundle, ref_options)
    reference.key = key
    report: dict = {"engine": options.engine, "compute": options.compute, "threshold": threshold, "graphs": [],
                    "random_weights": bool(getattr(bundle, "random_weights", False)),
                    "inputs": "a given image" if rgb is not None else
                    f"a scene of the bundle's objects rendered from their model points at template poses (seed {seed})"}

    def session(graph):
        return bundle_session(bundle, graph, options)

    if "sam3_vision" in m.graphs:
        graphs, report["provider"] = _sam3_graphs(reference, session, m, bundle.arrays, scene, threshold, prompts)
        report["graphs"] += graphs
    if "dinov3" in m.graphs:
        r, provider = _descriptor_graph(reference, session, bundle, crops)
        report.setdefault("provider", provider)
        report["graphs"].append(r)
    for r in report["graphs"]:
        r.pop("got", None)
    report["ok"] = all(r["ok"] for r in report["graphs"])
    if detections and m.has_sam3:
        report["detections"] = detection_check(bundle, options, reference, scene, threshold)
        report["ok"] = report["ok"] and report["detections"]["ok"]
    timed = report.get("detections") or next((r for r in report["graphs"] if "seconds" in r), {})
    report["seconds"], report["seconds_fp32"] = timed.get("seconds"), timed.get("seconds_fp32")
    report["verdict"] = verdict(report)
    return report


class _GateDetector(Detector):
    """The pipeline on the bundle's first ``GATE_PROMPTS`` prompts: the gate's cost stays bounded at any set size."""

    @property
    def prompt_ids(self) -> np.ndarray:
        return super().prompt_ids[:GATE_PROMPTS]


def _detector(bundle, options: SessionOptions, threshold: float):
    from clon.runtime.descriptors import DescriptorExtractor
    from clon.runtime.proposals import Sam3Proposer

    config = DetectorConfig(score_threshold=threshold, tau_match=-1.0)  # every NMS survivor with its best object
    det = _GateDetector(bundle, DescriptorExtractor.from_bundle(bundle, options), config,
                        Sam3Proposer.from_bundle(bundle, options), session_options=options)
    det.log = lambda _msg: None
    return det


def _timed(det, rgb) -> tuple[object, float]:
    """The detections of a first call (compared) and the seconds of a second, warm call (the engine's time)."""
    first = det(rgb)
    t0 = time.perf_counter()
    det(rgb)
    return first, time.perf_counter() - t0


def _reference_detections(reference: Reference, rgb: np.ndarray, threshold: float) -> tuple:
    """(SAM 3 threshold, calibrated?, fp32 detections, fp32 warm seconds), once per ``reference``."""
    if reference.detections is None:
        ref_det = _detector(reference.bundle, reference.options, threshold)
        scores = ref_det.proposer.score_matrix(rgb, ref_det.prompt_ids, int(ref_det.config.chunk_size))
        calibrated = not bool((scores > threshold).any())
        thr = calibrated_threshold(scores, CALIBRATED_KEPT_PER_PROMPT) if calibrated else float(threshold)
        ref_det.config.score_threshold = thr
        reference.detections = (thr, calibrated, *_timed(ref_det, rgb))
    return reference.detections


def detection_check(bundle, options: SessionOptions, reference: Reference, rgb: np.ndarray, threshold: float) -> dict:
    """Both engines' final detections on the gate scene at one SAM 3 threshold: ``threshold``, or, where it
    keeps no query (random weights), the one keeping ``CALIBRATED_KEPT_PER_PROMPT`` per prompt on fp32."""
    thr, calibrated, ref, ref_s = _reference_detections(reference, rgb, threshold)
    det = _detector(bundle, options, thr)
    got, got_s = _timed(det, rgb)
    del det
    return {"threshold": thr, "calibrated": calibrated, "seconds_fp32": ref_s, "seconds": got_s,
            **compare_detections(ref, got, TAU_MATCH)}


def _box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of ``a`` [N,4] with every box of ``b`` [M,4] (xyxy)."""
    lt, rb = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: np.prod(np.clip(x[:, 2:] - x[:, :2], 0, None), axis=1)  # noqa: E731
    return inter / np.maximum(area(a)[:, None] + area(b)[None] - inter, 1e-9)


def compare_detections(ref, got, tau_match: float) -> dict:
    """Pair the two engines' detections (every proposal with its best object, ``tau_match`` -1) by box IoU;
    the gate needs, for every detection either side keeps at ``tau_match`` (or, where none is kept, every
    pair: the proposals' comparison), the same object, box IoU >= ``MIN_BOX_IOU`` and a score within
    ``SCORE_TOLERANCE``; a detection without a partner is allowed only within the tolerance of ``tau_match``."""
    rb, gb = np.asarray(ref.boxes_xyxy, np.float64).reshape(-1, 4), np.asarray(got.boxes_xyxy, np.float64).reshape(-1, 4)
    rs, gs = np.asarray(ref.scores, np.float64), np.asarray(got.scores, np.float64)
    iou = _box_iou(rb, gb) if len(rb) and len(gb) else np.zeros((len(rb), len(gb)))
    pairs, used = [], set()
    for i in np.argsort(-rs):
        order = [j for j in np.argsort(-iou[i]) if j not in used and iou[i, j] >= MIN_BOX_IOU] if len(gb) else []
        if order:
            used.add(order[0])
            pairs.append((int(i), int(order[0])))
    kept = lambda s: s > tau_match - SCORE_TOLERANCE  # noqa: E731
    at_tau = [(i, j) for i, j in pairs if kept(rs[i]) or kept(gs[j])]
    relevant = at_tau or pairs
    bad = [(i, j) for i, j in relevant if int(ref.object_ids[i]) != int(got.object_ids[j]) or abs(rs[i] - gs[j]) > SCORE_TOLERANCE]
    lone_ref = [i for i in range(len(rs)) if i not in {p[0] for p in pairs} and rs[i] > tau_match + SCORE_TOLERANCE]
    lone_got = [j for j in range(len(gs)) if j not in used and gs[j] > tau_match + SCORE_TOLERANCE]
    return {"fp32": len(rs), "engine": len(gs), "kept_fp32": int((rs > tau_match).sum()), "kept": int((gs > tau_match).sum()),
            "tau_match": float(tau_match), "compared": len(relevant), "at_tau_match": bool(at_tau),
            "min_box_iou": float(min((iou[i, j] for i, j in relevant), default=1.0)),
            "max_score_diff": float(max((abs(rs[i] - gs[j]) for i, j in relevant), default=0.0)),
            "object_flips": sum(int(ref.object_ids[i]) != int(got.object_ids[j]) for i, j in relevant),
            "unpaired": len(lone_ref) + len(lone_got), "ok": bool(relevant) and not bad and not lone_ref and not lone_got}


def _kept_text(k: dict) -> str:
    return (f"kept {k['kept']} vs {k['kept_fp32']} fp32 ({k['flipped']} flipped, "
            f"{k['flipped_beyond_tolerance']} beyond tolerance)")


def _any_compared(k: dict) -> bool:
    return k["compared"] or bool(k.get("calibrated", {}).get("compared"))


def verdict(report: dict) -> str:
    """"passed"; "FAILED" (an output or a kept-query comparison disagrees); or "NOT PASSED": every
    output agrees but the kept-query check compared no query at any threshold, so it shows nothing."""
    if report["ok"]:
        return "passed"
    empty = {id(r) for r in report["graphs"] if "kept" in r and not _any_compared(r["kept"])}
    failed = [r for r in report["graphs"] if not r["ok"] and not (id(r) in empty and r["outputs_ok"])]
    d = report.get("detections")
    if d is not None and not d["ok"] and d["compared"]:
        failed.append(d)
    return "FAILED" if failed else "NOT PASSED"


def detection_line(d: dict) -> str:
    """One line of the final-detection comparison."""
    where = (f"at tau_match {d['tau_match']:g}" if d["at_tau_match"] else
             f"every proposal's best object (none reaches tau_match {d['tau_match']:g} on this scene)")
    thr = f"SAM 3 threshold {d['threshold']:.4g}" + (" (calibrated: none reach the threshold)" if d["calibrated"] else "")
    state = "ok" if d["ok"] else "NOT COMPARED" if not d["compared"] else "FAILED"
    return (f"  detections    {d['kept']} vs {d['kept_fp32']} fp32 kept; {d['compared']} compared {where}, {thr}: "
            f"{d['object_flips']} object flips, min box IoU {d['min_box_iou']:.3f}, max score diff "
            f"{d['max_score_diff']:.4f}, {d['unpaired']} unpaired  {state}")


def first_failure(report: dict) -> str:
    """The first disagreement of a report, named (graph, output, cosine, error), for a one-line refusal."""
    for r in report["graphs"]:
        for name, v in r["outputs"].items():
            if v["cosine"] < MIN_COSINE or v["err_of_range"] > MAX_ERR_OF_RANGE:
                return (f"graph {r['graph']} output {name}: cosine {v['cosine']:.6f} (gate >= {MIN_COSINE}), error "
                        f"{100 * v['err_of_range']:.2f} % of range (gate <= {100 * MAX_ERR_OF_RANGE:g} %)")
        if not r["ok"] and "per_template" in r:
            worst = min(r["per_template"], key=lambda t: t["cosine"])
            return (f"graph {r['graph']} output cls_token: template (object {worst['object']}, view {worst['view']}) "
                    f"cosine {worst['cosine']:.6f} (gate >= {MIN_COSINE})")
        if not r["ok"] and "kept" in r:
            return f"graph {r['graph']} kept queries: " + _kept_text(r["kept"].get("calibrated") or r["kept"])
    d = report.get("detections")
    if d is not None and not d["ok"]:
        return "final detections: " + detection_line(d).split("  detections    ", 1)[-1]
    return "no disagreement"


def report_lines(report: dict) -> list[str]:
    lines = []
    if report.get("random_weights"):
        lines.append("WARNING: this bundle was built from RANDOM weights: the check compares the two engines on its "
                     "graphs (valid for the engine choice), but no score of it means anything")
    if report.get("inputs"):
        lines.append(f"inputs: {report['inputs']}")
    lines.append(f"engine {report['engine']} ({report.get('provider', '?')}) vs onnxruntime fp32, same inputs "
                 f"(gate: cosine >= {MIN_COSINE}, max error <= {MAX_ERR_OF_RANGE:.0%} of range, kept queries may differ "
                 f"only within {SCORE_TOLERANCE} of the threshold {report['threshold']:.3f}):")
    for r in report["graphs"]:
        worst_cos = min(v["cosine"] for v in r["outputs"].values())
        worst_err = max(v["err_of_range"] for v in r["outputs"].values())
        line = f"  {r['graph']:13s} min cosine {worst_cos:.6f}  max error {100 * worst_err:.3f} % of range"
        if "kept" in r:
            k = r["kept"]
            if k["compared"]:
                line += "  " + _kept_text(k)
            else:
                line += f"  kept queries at {k['threshold']:.3f}: not compared: 0 kept queries on both sides"
                c = k.get("calibrated")
                if c is not None and c["compared"]:
                    line += (f"; at the calibrated threshold {c['threshold']:.4g} (~{c['kept_per_prompt']:g} fp32 queries "
                             f"per prompt): " + _kept_text(c))
        if "per_template" in r:
            worst = min(r["per_template"], key=lambda t: t["cosine"])
            line += (f"  per template: min cosine {worst['cosine']:.6f} (object {worst['object']} view {worst['view']}, "
                     f"{len(r['per_template'])} templates)")
        empty = "kept" in r and r["outputs_ok"] and not _any_compared(r["kept"])
        lines.append(line + ("  ok" if r["ok"] else "  NOT COMPARED" if empty else "  FAILED"))
    if "detections" in report:
        lines.append(detection_line(report["detections"]))
    v = verdict(report)
    if v == "passed":
        calibrated = [r["kept"]["calibrated"]["threshold"] for r in report["graphs"] if "kept" in r and not r["kept"]["compared"]]
        lines.append("gate passed" + (f" (kept queries compared at the calibrated threshold {calibrated[0]:.4g}: none "
                                      f"reach {report['threshold']:.3f} on this frame)" if calibrated else "")
                     + (" - on RANDOM-weight graphs" if report.get("random_weights") else ""))
    elif v == "NOT PASSED":
        lines.append("gate NOT PASSED: the kept-query check compared nothing (0 kept queries on both sides at every "
                     "threshold tried); nothing shows this engine keeps the same queries")
    else:
        lines.append("gate FAILED: do not run this bundle with this engine")
    return lines
