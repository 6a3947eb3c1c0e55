"""Benchmark harness pieces that need no worker processes: threshold calibration, object-set subsets,
the torch-session adapter, the reference post-processing, projections/targets, micro-benchmark inputs."""

from __future__ import annotations

import numpy as np
import pytest

from clon.benchmarks import latency
from clon.benchmarks.latency import micro
from clon.benchmarks.latency.options import _parse_hw
from clon.errors import ClonError


# The paper's appendix table "latency and memory consumption per image", row "Ours" (GPU, SAM 3 per prompt):
# dataset, # target objects, # proposals, detection memory (GB), detection time (s).
PAPER_TABLE = """
IC-BIN  2 15 5.61  0.79
TUD-L   3  5 5.02  1.26
LM-O    8 22 5.86  3.83
YCB-V  21  8 5.79  4.74
ITODD  28 20 6.15 26.36
T-LESS 30 12 6.37 12.67
HB     33 13 6.45 12.46
"""


def test_prompt_counts_and_paper_rows_match_the_paper():
    assert [latency.prompts_for(n) for n in latency.DEFAULT_SIZES] == [10, 14, 34, 86, 114, 122, 134]
    table = {int(n): {"dataset": d, "proposals": int(p), "det_memory_gb": float(m), "det_time_s": float(s)}
             for d, n, p, m, s in (line.split() for line in PAPER_TABLE.strip().splitlines())}
    assert latency.PAPER_ROWS == table
    assert tuple(sorted(table)) == latency.DEFAULT_SIZES


def test_report_lays_out_the_paper_rows_beside_the_measured_ones():
    """Each measured size of a paper dataset gets the paper's row under it; other sizes are 'custom'."""
    from clon.benchmarks.latency.options import BenchOptions
    from clon.benchmarks.latency.report import build_report, report_markdown

    results = [_rows("clon-fp32", lambda p: 10 + 1.0 * p)]
    results[0]["rows"][1]["objects"] = 5  # not a paper size (P stays 14: the report takes P from the row)
    rep = build_report(BenchOptions(random="tiny", sizes=(2, 5)), {}, results, [], None, 0.5, None, True, 1.0)
    assert [r["dataset"] for r in rep["ratios"]] == ["IC-BIN", None]
    assert rep["paper"]["2"] == {"dataset": "IC-BIN", "proposals": 15, "det_memory_gb": 5.61, "det_time_s": 0.79}
    md = report_markdown(rep)
    assert "| IC-BIN (2) | 10 | *paper: Ours (GPU, SAM 3 per prompt)* | 15 (after) | – | 5.61 (GPU) | 0.79 | – |" in md
    assert "| IC-BIN (2) | 10 | clon-fp32 |" in md and "| custom (5) | 14 | clon-fp32 |" in md
    assert md.count("*paper: Ours") == 1


def test_tiny_report_never_says_no_against_full_size_targets():
    from clon.benchmarks.latency.options import BenchOptions
    from clon.benchmarks.latency.report import build_report, report_markdown

    results = [_rows("clon-fp32", lambda p: 10 + 1.0 * p), _rows("reference", lambda p: 0.5 * p), _rows("floor", lambda p: 1.0 * p)]
    rep = build_report(BenchOptions(random="tiny", sizes=(2, 3)), {}, results, [], None, 0.5, None, True, 1.0)
    assert rep["tiny_models"] is True
    md = report_markdown(rep)
    targets = md.split("## Targets", 1)[1]
    assert "| NO |" not in targets and targets.count("| not meaningful at tiny size |") >= 4
    share = next(line for line in targets.splitlines() if line.startswith("| non-network share"))
    assert "| <= 5 (full size) |" in share and " %" in share.split("|")[3]  # the value printed as a percentage too
    full = build_report(BenchOptions(random="full", sizes=(2, 3)), {}, results, [], None, 0.5, None, True, 1.0)
    assert "| NO |" in report_markdown(full).split("## Targets", 1)[1]


def test_calibrated_threshold_keeps_k_queries_per_prompt():
    scores = np.random.default_rng(0).uniform(0.2, 0.4, (6, 200))
    for k in (1, 2, 5):
        thr = latency.calibrated_threshold(scores, k)
        assert int((scores > thr).sum()) == 6 * k
    assert (scores > latency.calibrated_threshold(scores, 0)).sum() == 0
    with pytest.raises(ClonError):
        latency.calibrated_threshold(np.zeros(5), 2)


def test_cli_parsing_errors_name_the_flag():
    assert latency.parse_sizes("8,2,2,3") == [2, 3, 8]
    for bad in ("", "a,b", "0,2"):
        with pytest.raises(latency.BenchError, match="--sizes"):
            latency.parse_sizes(bad)
    with pytest.raises(latency.BenchError, match="--paths"):
        latency.parse_list("clon,gpu", latency.PATH_KINDS, "--paths")
    with pytest.raises(latency.BenchError, match="--image-size"):
        _parse_hw("640")


def _bundle(tmp_path, n_objects=3, order=None):
    from clon.artifacts.bundle import read_bundle
    from clon.artifacts.manifest import ObjectEntry
    from clon.export.pack import cue_record, write_packed
    from clon.export.toy_bundle import synthetic_object_arrays, toy_dinov3_graph

    memory = latency.synthetic_memory(n_objects)
    prompts = latency.synthetic_prompts(memory)
    if order is not None:
        prompts = [prompts[i] for i in order]
    arrays = synthetic_object_arrays(n_objects, dim=8, n_patches=4, n_views=3, n_points=5)
    arrays["prompt_features"] = np.arange(len(prompts), dtype=np.float32)[:, None, None] * np.ones((1, 32, 4), np.float32)
    arrays["prompt_mask"] = np.ones((len(prompts), 32), np.int64)
    objects = [ObjectEntry(obj_id=i + 1, name=n, index=i) for i, (n, _) in enumerate(memory)]
    path = write_packed(tmp_path / "b.clon", {"dinov3": toy_dinov3_graph(tmp_path / "dinov3.onnx", size=32)}, None, arrays,
                        objects, prompts, cue_record(0.5, 0.1, 0.5), model_info={},
                        preprocessing={"dinov3": {"size": 32, "patch": 16}}, precision="fp32")
    return read_bundle(path, cache_dir=tmp_path / "cache")


def test_subset_bundle_keeps_the_first_objects_and_their_prompt_prefix(tmp_path):
    b = _bundle(tmp_path)
    assert len(b.manifest.prompts) == latency.prompts_for(3)
    sub = latency.subset_bundle(b, 2)
    assert [o.obj_id for o in sub.manifest.objects] == [1, 2]
    assert len(sub.manifest.prompts) == latency.prompts_for(2)
    assert {p.obj_id for p in sub.manifest.prompts} == {-1, 1, 2}
    assert sub.arrays["template_cls"].shape[0] == 2 and sub.arrays["model_points_mm"].shape[0] == 2
    assert sub.arrays["prompt_features"][:, 0, 0].tolist() == list(range(10))  # prompt ids index the full table
    assert sum(p.is_colour for p in sub.manifest.prompts) == 2
    assert b.manifest.objects and len(b.arrays["template_cls"]) == 3  # the original is untouched
    with pytest.raises(latency.BenchError, match="4 objects"):
        latency.subset_bundle(b, 4)


def test_subset_bundle_refuses_prompts_that_are_not_a_prefix(tmp_path):
    n = latency.prompts_for(3)
    order = list(range(2, n)) + [0, 1]  # generic prompts last
    with pytest.raises(latency.BenchError, match="prefix"):
        latency.subset_bundle(_bundle(tmp_path, order=order), 1)


def test_torch_session_behaves_like_an_ort_session():
    import torch

    from clon.benchmarks.latency.reference_torch import TorchSession
    from clon.runtime.session_types import NodeArg

    class Two(torch.nn.Module):
        def forward(self, a, b):
            return a + b, a * b

    s = TorchSession(Two(), [NodeArg("a", [2], "tensor(float)"), NodeArg("b", [2], "tensor(float)")],
                     [NodeArg("sum", [2], "tensor(float)"), NodeArg("prod", [2], "tensor(float)")], {"clon.graph": "two"})
    a, b = np.array([1.0, 2.0], np.float32), np.array([3.0, 4.0], np.float32)
    prod, total = s.run(["prod", "sum"], {"b": b, "a": a})
    assert prod.tolist() == [3.0, 8.0] and total.tolist() == [4.0, 6.0]
    assert [o.tolist() for o in s.run(None, {"a": a, "b": b})] == [[4.0, 6.0], [3.0, 8.0]]
    assert [i.name for i in s.get_inputs()] == ["a", "b"] and s.get_modelmeta().custom_metadata_map["clon.graph"] == "two"
    with pytest.raises(ClonError, match="missing inputs"):
        s.run(None, {"a": a})
    with pytest.raises(ClonError, match="no output"):
        s.run(["nope"], {"a": a, "b": b})


def test_torch_dinov3_session_matches_the_exported_graph(tiny_models, tiny_export, tiny_sessions):
    from clon.benchmarks.latency.reference_torch import torch_sessions

    sessions = torch_sessions(None, tiny_models[1].model, tiny_export.graphs)
    x = np.random.default_rng(0).normal(size=(2, 3, 224, 224)).astype(np.float32)
    got = sessions["dinov3"].run(["cls_token", "patch_tokens"], {"pixel_values": x})
    ref = tiny_sessions["dinov3"].run(["cls_token", "patch_tokens"], {"pixel_values": x})
    for g, r in zip(got, ref):
        assert g.shape == r.shape and np.max(np.abs(g - r)) < 1e-3 * max(1.0, np.abs(r).max())
    assert [o.name for o in sessions["dinov3"].get_outputs()] == [o.name for o in tiny_sessions["dinov3"].get_outputs()]


def test_reference_postprocess_matches_the_runtime_upsampling():
    import torch

    from clon.benchmarks.latency.reference_torch import reference_postprocess
    from clon.runtime.proposals import query_scores, upsample_masks

    rng = np.random.default_rng(1)
    logits = rng.normal(size=(1, 20)).astype(np.float32)
    presence = np.array([[0.3]], np.float32)
    masks = rng.normal(size=(1, 20, 16, 16)).astype(np.float32)
    boxes = rng.uniform(0, 1, (1, 20, 4)).astype(np.float32)
    thr = float(np.sort(query_scores(logits, presence)[0])[-4])  # keeps the top 3
    m, b, s = reference_postprocess(*(torch.from_numpy(a) for a in (logits, presence, masks, boxes)), (48, 64), thr)
    keep = np.flatnonzero(query_scores(logits, presence)[0] > thr)
    assert len(keep) == 3 and m.shape == (3, 48, 64) and b.shape == (3, 4)
    assert np.allclose(b, boxes[0, keep] * [64, 48, 64, 48])
    ours = upsample_masks(masks[0, keep], (48, 64)).unpack()
    assert np.mean(m == ours) > 0.995  # same bilinear (half-pixel centres); only ties at 0 may differ


def _rows(path, per_p):
    """Synthetic worker rows: total = per_p(P) with all time in prompt decoding except a fixed encoder."""
    rows = []
    for n in (2, 3):
        p = latency.prompts_for(n)
        total = per_p(p)
        stages = {k: {"median": 0.0, "iqr": 0.0, "n": 1} for k in latency.STAGES}
        stages["total"] = {"median": total, "iqr": 0.0, "n": 1}
        stages["image_encoder"]["median"] = 0.5 * total
        stages["prompt_decoding"]["median"] = (0.5 if path == "floor" else 0.45) * total  # a floor is network only
        rows.append({"objects": n, "prompts": p, "path": path, "stages": stages, "counts": {}, "extra": {},
                     "peak_rss_gb": 1.0 + 0.01 * p, "rss_before_gb": 0.5, "non_network_share": 0.05})
    return {"spec": {"name": path, "path": path.split("-")[0]}, "rows": rows}


def test_projection_ratios_and_targets():
    results = [_rows("clon-fp32", lambda p: 10 + 1.0 * p), _rows("reference", lambda p: 20.0 * p), _rows("floor", lambda p: 9 + 1.0 * p)]
    r = latency.ratios(results, "clon-fp32", (2, 3))
    assert r[0]["prompts"] == 10 and r[0]["reference_over_clon"] == pytest.approx(200 / 20)
    assert r[1]["clon_over_floor"] == pytest.approx(24 / 23)
    t = {x["name"]: x for x in latency.targets(results, "clon-fp32", (2, 3), None, full_size=True)}
    t122 = t["reference / clon at 122 prompts"]
    assert t122["how"].startswith("projected") and t122["value"] == pytest.approx(20 * 122 / 132) and t122["met"] is True
    assert t["reference / clon at 10 prompts"]["how"] == "measured" and t["reference / clon at 10 prompts"]["met"] is True
    assert t["clon total / floor"]["value"] == pytest.approx(20 / 19) and t["clon total / floor"]["met"] is True
    assert t["per-image memory growth per prompt (GB)"]["value"] == pytest.approx(0.01)
    share = t["non-network share of clon total (%)"]  # value and goal in the same unit (a percentage)
    assert share["value"] == pytest.approx(5.0) and share["unit"] == "%" and share["target"].startswith("<= 5 ")
    assert share["met"] is True
    small = {x["name"]: x for x in latency.targets(results, "clon-fp32", (2, 3), None, full_size=False)}
    assert small["non-network share of clon total (%)"]["met"] is None  # not judged on models that are not full size
    slow = [_rows("clon-fp32", lambda p: 10 + 1.0 * p), _rows("reference", lambda p: 0.5 * p), _rows("floor", lambda p: 1.0 * p)]
    micro_nms = {"nms": [{"masks": 200, "speedup": 3.0}]}
    full = {x["name"]: x for x in latency.targets(slow, "clon-fp32", (2, 3), micro_nms, full_size=True)}
    assert full["reference / clon at 10 prompts"]["judged"] == "NO" and full["clon total / floor"]["judged"] == "NO"
    tiny = {x["name"]: x for x in latency.targets(slow, "clon-fp32", (2, 3), micro_nms, full_size=False, tiny=True)}
    for name in ("reference / clon at 122 prompts", "reference / clon at 10 prompts", "clon total / floor",
                 "non-network share of clon total (%)", "peak RSS clon-fp32 (GB)"):
        assert tiny[name]["met"] is None and tiny[name]["judged"] == latency.NOT_MEANINGFUL_TINY, name
    assert tiny["numba NMS speed-up at 200 masks"]["judged"] == "NO"  # a model-free kernel is judged at any size
    int8 = _rows("clon-int8", lambda p: 5 + 1.0 * p)
    for row, peak in zip(int8["rows"], (2.4, 2.2)):
        row["peak_rss_gb"], row["warmup_peak_rss_gb"] = 2.0, peak  # the warm-up image's peak counts
    t8 = {x["name"]: x for x in latency.targets(results + [int8], "clon-fp32", (2, 3), None, full_size=True)}["peak RSS clon-int8 (GB)"]
    assert t8["value"] == pytest.approx(2.4) and t8["met"] is True and t8["target"].startswith("<= 2.5")
    int8["rows"][1]["peak_rss_gb"] = 2.6
    t8 = {x["name"]: x for x in latency.targets(results + [int8], "clon-fp32", (2, 3), None, full_size=True)}["peak RSS clon-int8 (GB)"]
    assert t8["judged"] == "NO"
    one = latency.projection({10: results[1]["rows"][0]}, "reference")
    assert one(20) == pytest.approx(0.05 * 200 + 0.95 * 200 * 2)  # per-prompt stages scale, the rest is fixed


def test_floor_takes_the_faster_implementation_per_stage():
    """Old floor: clon's own ORT graphs only, so an encoder slower than PyTorch's set a floor above PyTorch."""
    ort_floor = _rows("floor", lambda p: 20 + 1.0 * p)  # encoder 0.5 * total, decoding 0.5 * total
    torch_sdpa = _rows("torch", lambda p: 10 + 3.0 * p)  # faster encoder, slower decoding
    clon = _rows("clon-fp32", lambda p: 22 + 1.0 * p)
    idx = {(r["path"], r["objects"]): r for res in (ort_floor, torch_sdpa, clon) for r in res["rows"]}
    best, winners = latency.floor_of_best(idx, 2)  # P = 10: ORT 15 + 15, torch 20 + 18
    assert winners == {"image_encoder": "floor", "prompt_decoding": "floor"} and best == pytest.approx(30.0)
    fast_torch = _rows("torch", lambda p: 4 + 1.0 * p)  # encoder 7 < 15 at P = 10
    fast_torch["rows"][0]["stages"]["prompt_decoding"]["median"] = 100.0  # ... but decoding slower than ORT's 15
    idx.update({(r["path"], r["objects"]): r for r in fast_torch["rows"]})
    best, winners = latency.floor_of_best(idx, 2)
    assert winners["image_encoder"] == "torch" and best == pytest.approx(7.0 + 15.0)
    r = latency.ratios([ort_floor, fast_torch, clon], "clon-fp32", (2,))[0]
    assert r["clon_over_floor"] == pytest.approx(32 / 22) and r["clon_over_ort_floor"] == pytest.approx(32 / 30)
    assert r["encoder_clon_over_sdpa"] == pytest.approx(16 / 7)
    t = {x["name"]: x for x in latency.targets([ort_floor, fast_torch, clon], "clon-fp32", (2,), None, full_size=True)}
    assert t["clon image encoder / PyTorch sdpa's"]["judged"] == "NO"


def test_non_network_share():
    st = {k: 0.0 for k in latency.STAGES}
    st.update(total=10.0, image_encoder=6.0, prompt_decoding=3.0, nms=0.5, crops=0.5)
    assert latency.non_network_share(st) == pytest.approx(0.1)


def test_micro_inputs_and_nms_agreement():
    masks, scores = micro.synthetic_masks(24, (60, 80), seed=3)
    assert masks.shape == (24, 60, 80) and masks.any(axis=(1, 2)).all() and scores.shape == (24,)
    rows = micro.bench_nms((12, 24), repeats=1, image_hw=(60, 80))
    assert [r["masks"] for r in rows] == [12, 24] and all(r["agree"] for r in rows)
    assert all(0 < r["kept"] < r["masks"] for r in rows)  # clusters of near-duplicates are merged
    rgb, mask = micro.synthetic_template((60, 80))
    from clon.artifacts import cue_weights as cues

    assert micro.hs_entropy_numpy(rgb, mask) == pytest.approx(cues.hs_entropy(rgb, mask), abs=1e-12)


def test_reference_total_includes_the_prompts_it_did_not_run():
    """--reference-prompts N: stages arrive scaled by P/N; the measured total must be scaled to match."""
    from clon.benchmarks.latency.worker import _scaled_total

    measured = {"preprocess": 1.0, "image_encoder": 40.0, "text_encoder": 0.0, "prompt_decoding": 10.0,
                "mask_upsampling": 0.0, "nms": 0.5, "total": 1.0 + 8.0 + 2.0 + 0.5}  # 2 of 10 prompts run
    out = _scaled_total(dict(measured), {"time_scale": 5.0, "prompts_run": 2})
    assert out["total"] == pytest.approx(1.0 + 40.0 + 10.0 + 0.5)
    assert _scaled_total(dict(measured), {})["total"] == measured["total"]  # nothing to scale


def test_projection_ignores_a_falling_fit_from_timing_noise():
    """Two noisy tiny sizes can give a negative slope; the projection then comes from the parts."""
    def row(p, total, decode):
        return {"prompts": p, "stages": {"total": {"median": total}, "prompt_decoding": {"median": decode},
                                         "mask_decoding": {"median": 0.0}, "mask_upsampling": {"median": 0.0}}}

    f = latency.projection({6: row(6, 1.30, 0.6), 10: row(10, 1.25, 1.0)}, "clon")
    assert f(122) == pytest.approx(0.25 + 1.0 * 122 / 10)  # fixed 0.25 s + 0.1 s per prompt, from P=10
    rising = latency.projection({6: row(6, 1.0, 0.6), 10: row(10, 2.0, 1.0)}, "clon")
    assert rising(14) == pytest.approx(3.0)  # the line through both sizes


def test_the_warm_up_images_peak_rss_is_kept_beside_the_timed_ones():
    """A first image that peaks above the steady state (e.g. a fresh process) must not vanish with the warm-up."""
    from clon.benchmarks.latency.machine import reset_peak_rss
    from clon.benchmarks.latency.worker import _aggregate, _image_measure

    if not reset_peak_rss():
        pytest.skip("this kernel does not let a process reset its VmHWM (/proc/self/clear_refs)")
    calls = []

    def run():
        calls.append(1)
        if len(calls) == 1:  # the warm-up image: ~300 MB touched, then freed
            block = np.ones(300 * 2**20, np.uint8)
            assert block.sum() > 0
            del block
        return {"total": 0.01}, {}, {}

    row = _aggregate(_image_measure(run, repeats=2, warmup=1, reset_ok=True))
    assert len(calls) == 3
    assert row["warmup_peak_rss_gb"] - row["peak_rss_gb"] > 0.2
    assert _aggregate(_image_measure(run, repeats=1, warmup=0, reset_ok=True))["warmup_peak_rss_gb"] is None
