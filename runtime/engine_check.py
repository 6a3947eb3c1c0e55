"""Gate an engine/compute choice (e.g. OpenVINO bf16) against onnxruntime fp32 on the same inputs.

Graph by graph, so errors do not compound and only two sessions of one graph are alive at a time: the
image goes through fp32 vision, its features through both decoders, the fp32 decoder's top queries
through both mask heads, template-like crops through both descriptors. Per output: cosine and max error
relative to the fp32 output's range. On the decoder's scores: which queries each keeps at the score
threshold; a query kept by one and not the other is allowed only within ``SCORE_TOLERANCE`` of the
threshold (a score that close may flip under any rounding). A check that compared nothing (no query
passes the threshold on either side, as with random weights, or real ones on the synthetic frame) is
never a pass: the kept queries are then compared at a threshold calibrated on the fp32 scores to keep
``CALIBRATED_KEPT_PER_PROMPT`` per prompt (``runtime/threshold_calibration.py``, the rule of ``--kept-per-prompt``),
and the report says so.
"""

from __future__ import annotations

import numpy as np

from clon.runtime.config import SAM3_SCORE_THRESHOLD
from clon.runtime.preprocess import preprocess
from clon.runtime.threshold_calibration import calibrated_threshold
from clon.runtime.proposals import query_scores
from clon.runtime.sessions import SessionOptions, bundle_session

MIN_COSINE = 0.999
MAX_ERR_OF_RANGE = 0.05
SCORE_TOLERANCE = 0.02
CALIBRATED_KEPT_PER_PROMPT = 5  # of SAM 3's 200 queries: enough to compare, few enough to sit in the score tail


def agreement(ref: np.ndarray, got: np.ndarray) -> dict:
    """Cosine and max |ref - got| / range(ref) of one output (range 0: relative to max |ref|, or absolute)."""
    a, b = np.asarray(ref, np.float64).ravel(), np.asarray(got, np.float64).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    cos = 1.0 if na == nb == 0 else float(a @ b / (na * nb)) if na and nb else 0.0
    scale = float(np.ptp(a)) or float(np.abs(a).max()) or 1.0
    return {"cosine": cos, "err_of_range": float(np.abs(a - b).max() / scale) if a.size else 0.0}


def _compare(name: str, ref_session, session, feeds: dict) -> tuple[list[np.ndarray], dict]:
    ref = ref_session.run(None, feeds)
    got = session.run(None, feeds)
    names = [o.name for o in ref_session.get_outputs()]
    per = {n: agreement(r, g) for n, r, g in zip(names, ref, got)}
    ok = all(v["cosine"] >= MIN_COSINE and v["err_of_range"] <= MAX_ERR_OF_RANGE for v in per.values())
    return ref, {"graph": name, "outputs": per, "outputs_ok": ok, "ok": ok, "got": dict(zip(names, got))}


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


def check_engine(bundle, options: SessionOptions, threshold: float = SAM3_SCORE_THRESHOLD, prompts: int = 4, crops: int = 4,
                 seed: int = 0) -> dict:
    """Per-graph agreement of ``options`` with onnxruntime fp32 (same threads) on one synthetic frame."""
    rng = np.random.default_rng(seed)
    ref_options = SessionOptions(threads=options.threads)
    m = bundle.manifest
    report: dict = {"engine": options.engine, "compute": options.compute, "threshold": threshold, "graphs": [],
                    "random_weights": bool(getattr(bundle, "random_weights", False))}

    def pair(graph):
        return bundle_session(bundle, graph, ref_options), bundle_session(bundle, graph, options)

    if "sam3_vision" in m.graphs:
        rgb = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        ref_s, s = pair("sam3_vision")
        report["provider"] = s.get_providers()[0]
        outs, r = _compare("sam3_vision", ref_s, s, {"pixel_values": preprocess(rgb, m.sam3)})
        feats = dict(zip((o.name for o in ref_s.get_outputs()), outs))
        report["graphs"].append(r)
        del ref_s, s
        arrays = bundle.arrays
        n = min(prompts, len(arrays["prompt_features"]))
        tf, tm = arrays["prompt_features"][:n], arrays["prompt_mask"][:n].astype(np.int64)
        ref_s, s = pair("sam3_decoder")
        outs, r = _compare("sam3_decoder", ref_s, s, {"fpn_2": feats["fpn_2"], "pos_2": feats["pos_2"],
                                                      "text_features": tf, "text_mask": tm})
        dec = dict(zip((o.name for o in ref_s.get_outputs()), outs))
        ref_scores = query_scores(dec["pred_logits"], dec["presence_logits"])
        r["kept"] = kept_check(ref_scores, query_scores(r["got"]["pred_logits"], r["got"]["presence_logits"]), threshold)
        r["ok"] = r["ok"] and r["kept"]["ok"]
        report["graphs"].append(r)
        del ref_s, s
        top = np.argsort(-ref_scores, axis=1)[:, :2]
        queries = np.take_along_axis(dec["queries"], top[..., None], axis=1)
        ref_s, s = pair("sam3_mask")
        _, r = _compare("sam3_mask", ref_s, s, {"fpn_0": feats["fpn_0"], "fpn_1": feats["fpn_1"], "memory": dec["memory"],
                                                "text_features": tf, "text_mask": tm, "queries": queries})
        report["graphs"].append(r)
        del ref_s, s
    if "dinov3" in m.graphs:
        ref_s, s = pair("dinov3")
        report.setdefault("provider", s.get_providers()[0])
        size = m.descriptor.size
        x = rng.normal(size=(crops, 3, size, size)).astype(np.float32)
        _, r = _compare("dinov3", ref_s, s, {ref_s.get_inputs()[0].name: x})
        report["graphs"].append(r)
        del ref_s, s
    for r in report["graphs"]:
        r.pop("got", None)
    report["ok"] = all(r["ok"] for r in report["graphs"])
    report["verdict"] = verdict(report)
    return report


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
    return "FAILED" if failed else "NOT PASSED"


def report_lines(report: dict) -> list[str]:
    lines = []
    if report.get("random_weights"):
        lines.append("WARNING: this bundle was built from RANDOM weights: the check compares the two engines on its "
                     "graphs (valid for the engine choice), but no score of it means anything")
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
        empty = "kept" in r and r["outputs_ok"] and not _any_compared(r["kept"])
        lines.append(line + ("  ok" if r["ok"] else "  NOT COMPARED" if empty else "  FAILED"))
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
