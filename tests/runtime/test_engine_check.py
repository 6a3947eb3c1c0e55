"""The engine gate never passes a kept-query comparison that compared nothing, and warns on random
weights (the graph-by-graph run itself is in test_openvino_engine.py)."""

from __future__ import annotations

import numpy as np

from clon.runtime.engine_check import CALIBRATED_KEPT_PER_PROMPT, kept_check, report_lines, verdict


def _report(kept: dict | None, outputs_ok: bool = True, random_weights: bool = False) -> dict:
    graphs = [{"graph": "sam3_vision", "outputs": {"fpn_2": {"cosine": 1.0, "err_of_range": 0.0}}, "outputs_ok": True,
               "ok": True}]
    dec = {"graph": "sam3_decoder", "outputs": {"pred_logits": {"cosine": 0.99999 if outputs_ok else 0.5, "err_of_range": 0.001}},
           "outputs_ok": outputs_ok}
    if kept is not None:
        dec["kept"] = kept
    dec["ok"] = outputs_ok and (kept is None or kept["ok"])
    graphs.append(dec)
    rep = {"engine": "openvino", "compute": "auto", "threshold": 0.5, "provider": "OpenVINO-CPU-bf16", "graphs": graphs,
           "random_weights": random_weights}
    rep["ok"] = all(g["ok"] for g in graphs)
    return rep


def test_kept_check_calibrates_when_nothing_passes_the_threshold():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.05, 0.45, (4, 200))  # random weights: no score reaches 0.5
    k = kept_check(ref, ref + 1e-4, 0.5)
    assert not k["compared"] and k["kept"] == k["kept_fp32"] == 0
    cal = k["calibrated"]
    assert cal["compared"] and cal["kept_fp32"] == 4 * CALIBRATED_KEPT_PER_PROMPT and cal["threshold"] < 0.5
    assert k["ok"]  # something was compared, and it agrees
    gap = rng.uniform(0.05, 0.3, (4, 200))
    gap[:, :CALIBRATED_KEPT_PER_PROMPT] = 0.42  # the kept tail sits 0.06 above the calibrated threshold (0.36)
    bad = kept_check(gap, np.where(gap > 0.4, gap - 0.2, gap), 0.5)  # an engine that drops them all
    assert not bad["ok"] and bad["calibrated"]["flipped_beyond_tolerance"] == 4 * CALIBRATED_KEPT_PER_PROMPT
    real = kept_check(np.array([[0.1, 0.8]]), np.array([[0.1, 0.79]]), 0.5)
    assert real["compared"] and real["ok"] and "calibrated" not in real


def test_empty_comparison_is_never_gate_passed():
    empty = {"threshold": 0.5, "kept_fp32": 0, "kept": 0, "flipped": 0, "flipped_beyond_tolerance": 0, "compared": False,
             "ok": False, "calibrated": {"threshold": 0.3, "kept_fp32": 0, "kept": 0, "flipped": 0,
                                         "flipped_beyond_tolerance": 0, "compared": False, "ok": True,
                                         "kept_per_prompt": 5}}
    rep = _report(empty, random_weights=True)
    lines = report_lines(rep)
    assert verdict(rep) == "NOT PASSED" and not rep["ok"]
    assert lines[0].startswith("WARNING: this bundle was built from RANDOM weights")
    assert "not compared: 0 kept queries on both sides" in lines[-2] and lines[-2].endswith("NOT COMPARED")
    assert lines[-1].startswith("gate NOT PASSED") and not any("gate passed" in line for line in lines)


def test_calibrated_comparison_passes_and_says_at_which_threshold():
    rng = np.random.default_rng(1)
    ref = rng.uniform(0.05, 0.45, (4, 200))
    rep = _report(kept_check(ref, ref, 0.5), random_weights=True)
    lines = report_lines(rep)
    assert verdict(rep) == "passed"
    assert "not compared: 0 kept queries on both sides; at the calibrated threshold" in lines[-2]
    assert lines[-1].startswith("gate passed (kept queries compared at the calibrated threshold")
    assert lines[-1].endswith("on RANDOM-weight graphs")
    plain = report_lines(_report(kept_check(np.array([[0.1, 0.8]]), np.array([[0.1, 0.8]]), 0.5)))
    assert plain[-1] == "gate passed" and not plain[0].startswith("WARNING")


def test_a_disagreeing_output_fails_even_when_nothing_was_kept():
    empty = kept_check(np.full((2, 3), 0.1), np.full((2, 3), 0.1), 0.5)  # constant scores: the calibrated check keeps all
    rep = _report(empty, outputs_ok=False)
    assert verdict(rep) == "FAILED" and report_lines(rep)[-1].startswith("gate FAILED")
