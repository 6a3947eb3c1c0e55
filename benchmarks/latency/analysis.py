"""What a run's rows say: projections over the number of prompts, ratios between paths, the targets."""

from __future__ import annotations

from clon.benchmarks.latency.constants import (NETWORK_STAGES, PAPER_ROWS, TARGET_DECODER_GB_PER_PROMPT, TARGET_FLOOR_RATIO,
                                             TARGET_NMS_SPEEDUP, TARGET_NON_NETWORK, TARGET_PEAK_RSS_GB, TARGET_PEAK_RSS_INT8_GB, INT8_PATH,
                                             TARGET_REF_RATIO_10, TARGET_REF_RATIO_122)
from clon.benchmarks.latency.stats import linear_fit


def med(row: dict, stage: str = "total") -> float | None:
    return (row.get("stages", {}).get(stage) or {}).get("median")


def _row_index(results: list[dict]) -> dict[tuple[str, int], dict]:
    return {(r["path"], r["objects"]): r for res in results for r in res.get("rows", [])}


def projection(rows_by_p: dict[int, dict], kind: str):
    """t(P) for a path from its measured rows: a line through (P, total) over >= 2 sizes when it rises
    with P, else from the largest row's parts (per-prompt stages scale with P, the rest is fixed).
    Returns callable or None."""
    if not rows_by_p:
        return None
    ps = sorted(rows_by_p)
    totals = [med(rows_by_p[p]) for p in ps]
    fit = linear_fit(ps, totals)
    if fit is not None and fit[1] > 0:  # a non-increasing fit is timing noise (tiny graphs): use the parts
        a, b = fit
        return lambda p: a + b * p
    p0, row = ps[-1], rows_by_p[ps[-1]]
    per_prompt = ("image_encoder", "text_encoder", "prompt_decoding", "mask_decoding", "mask_upsampling") if kind == "reference" \
        else ("prompt_decoding", "mask_decoding", "mask_upsampling")
    if kind == "floor":
        per_prompt = ("prompt_decoding", "mask_decoding")
    var = sum(med(row, s) or 0.0 for s in per_prompt)
    fixed = totals[-1] - var
    return lambda p: fixed + var * p / p0


FLOOR_SOURCES = {"floor": "onnxruntime (clon's graphs, one call per prompt)", "torch": "PyTorch sdpa (the export's modules)"}


def floor_of_best(idx: dict, n: int) -> tuple[float | None, dict[str, str]]:
    """The floor made of the best implementation per network stage measured in this run: for each stage the
    faster of clon's ORT graphs called one by one (``floor`` path) and PyTorch sdpa (``torch`` path).
    Returns (seconds, {stage: winning path}); a stage one path did not time (0) is not a candidate."""
    rows = {k: idx[(k, n)] for k in FLOOR_SOURCES if (k, n) in idx}
    if "floor" not in rows:
        return None, {}
    total, winners = 0.0, {}
    for stage in NETWORK_STAGES:
        times = {k: med(r, stage) for k, r in rows.items() if med(r, stage)}
        if times:
            winners[stage] = min(times, key=times.get)
            total += times[winners[stage]]
    return total, winners


def ratios(results: list[dict], primary: str, sizes) -> list[dict]:
    idx = _row_index(results)
    out = []
    for n in sizes:
        clon = idx.get((primary, n))
        if clon is None:
            continue
        t = med(clon)
        r = {"objects": n, "prompts": clon["prompts"], "dataset": PAPER_ROWS.get(n, {}).get("dataset")}
        for name, key in (("reference", "reference_over_clon"), ("reference-eager", "reference_eager_over_clon"),
                          ("torch", "torch_over_clon")):
            other = idx.get((name, n))
            r[key] = (med(other) / t) if other and t else None
        floor = idx.get(("floor", n))
        best, winners = floor_of_best(idx, n)
        r["clon_over_floor"] = (t / best) if best else None
        r["floor_winners"] = winners
        r["clon_over_ort_floor"] = (t / med(floor)) if floor and med(floor) else None
        torch_row = idx.get(("torch", n))
        r["encoder_clon_over_sdpa"] = (med(clon, "image_encoder") / med(torch_row, "image_encoder")
                                       if torch_row and med(torch_row, "image_encoder") else None)
        r["non_network_share"] = clon.get("non_network_share")
        for path_name in [res["spec"]["name"] for res in results if res["spec"]["path"] == "clon" and res["spec"]["name"] != primary]:
            v = idx.get((path_name, n))
            r[f"{path_name}_over_{primary}"] = (med(v) / t) if v and t else None
            ref_row = idx.get(("reference", n))
            r[f"reference_over_{path_name}"] = (med(ref_row) / med(v)) if v and ref_row and med(v) else None
        ref = idx.get(("reference", n))
        if ref and (ref.get("extra") or {}).get("time_scale", 1.0) != 1.0:
            r["reference_extrapolated_from_prompts"] = ref["extra"].get("prompts_run")
        out.append(r)
    return out


def _decoder_gb_per_prompt(idx: dict, primary: str, sizes) -> float | None:
    """Slope of the clon path's per-image peak memory over the number of prompts (>= 2 sizes)."""
    pts = [(idx[(primary, n)]["prompts"], idx[(primary, n)]["peak_rss_gb"] - idx[(primary, n)]["rss_before_gb"])
           for n in sizes if (primary, n) in idx]
    fit = linear_fit([p for p, _ in pts], [g for _, g in pts])
    return None if fit is None else max(0.0, fit[1])


NOT_MEANINGFUL_TINY = "not meaningful at tiny size"


def targets(results: list[dict], primary: str, sizes, micro: dict | None, full_size: bool, tiny: bool = False) -> list[dict]:
    """The benchmark's targets against this run. The ratio, share and memory targets are set for full-size models: with
    ``tiny`` models they are reported with ``met`` None and ``judged`` :data:`NOT_MEANINGFUL_TINY`, never "NO"."""
    idx = _row_index(results)
    by_path: dict[str, dict[int, dict]] = {}
    for (path, _), row in idx.items():
        by_path.setdefault(path, {})[row["prompts"]] = row
    proj = {k: projection(by_path.get(k, {}), k) for k in (primary, "reference", "floor")}
    out = []

    def ratio_at(p):
        clon, ref = by_path.get(primary, {}).get(p), by_path.get("reference", {}).get(p)
        if clon and ref:
            return med(ref) / med(clon), "measured"
        if proj[primary] and proj["reference"]:
            return proj["reference"](p) / proj[primary](p), "projected from P=" + ",".join(str(x) for x in sorted(by_path["reference"]))
        return None, "not run"

    for p, tgt in ((122, TARGET_REF_RATIO_122), (10, TARGET_REF_RATIO_10)):
        v, how = ratio_at(p)
        out.append({"name": f"reference / clon at {p} prompts", "target": f">= {tgt}x", "value": v, "how": how,
                    "met": None if v is None else v >= tgt})
    fl = [med(idx[(primary, n)]) / floor_of_best(idx, n)[0] for n in sizes if (primary, n) in idx and floor_of_best(idx, n)[0]]
    out.append({"name": "clon total / floor", "target": f"<= {TARGET_FLOOR_RATIO}", "value": max(fl) if fl else None,
                "how": "worst size, measured; floor = best of onnxruntime and PyTorch sdpa per stage",
                "met": None if not fl else max(fl) <= TARGET_FLOOR_RATIO})
    enc = [med(idx[(primary, n)], "image_encoder") / med(idx[("torch", n)], "image_encoder") for n in sizes
           if (primary, n) in idx and ("torch", n) in idx and med(idx[("torch", n)], "image_encoder")]
    out.append({"name": "clon image encoder / PyTorch sdpa's", "target": "<= 1.0", "value": max(enc) if enc else None,
                "how": "worst size, measured (same run)", "met": None if not enc else max(enc) <= 1.0})
    nn = [idx[(primary, n)]["non_network_share"] for n in sizes if (primary, n) in idx and idx[(primary, n)]["non_network_share"] is not None]
    out.append({"name": "non-network share of clon total (%)", "target": f"<= {100 * TARGET_NON_NETWORK:.0f} (full size)",
                "value": 100 * max(nn) if nn else None, "unit": "%",
                "how": "worst size, measured" + ("" if full_size else " (not full-size models: not the target's regime)"),
                "met": None if not nn or not full_size else max(nn) <= TARGET_NON_NETWORK})
    probe = next((r.get("decoder_memory") for r in results if (r.get("decoder_memory") or {}).get("gb_per_prompt") is not None), None)
    if probe:
        out.append({"name": "decoder memory per prompt (GB)", "target": f"<= {TARGET_DECODER_GB_PER_PROMPT}", "value": probe["gb_per_prompt"],
                     "how": "peak of a 2-prompt minus a 1-prompt decoder call (arena off)",
                     "met": probe["gb_per_prompt"] <= TARGET_DECODER_GB_PER_PROMPT})
    dg = _decoder_gb_per_prompt(idx, primary, sizes)
    out.append({"name": "per-image memory growth per prompt (GB)", "target": "~0 (prompts are decoded in chunks)", "value": dg,
                "how": "slope of per-image peak RSS over prompts", "met": None})
    peaks = [max(idx[(primary, n)]["peak_rss_gb"], idx[(primary, n)].get("warmup_peak_rss_gb") or 0.0) for n in sizes if (primary, n) in idx]
    out.append({"name": f"peak RSS {primary} (GB)", "target": f"<= {TARGET_PEAK_RSS_GB} (full size fp32)", "value": max(peaks) if peaks else None,
                "how": "max over sizes, warm-up images included" + ("" if full_size else " (tiny models)"),
                "met": None if not peaks or not full_size else max(peaks) <= TARGET_PEAK_RSS_GB})
    int8 = [max(idx[(INT8_PATH, n)]["peak_rss_gb"], idx[(INT8_PATH, n)].get("warmup_peak_rss_gb") or 0.0) for n in sizes if (INT8_PATH, n) in idx]
    if int8:
        out.append({"name": f"peak RSS {INT8_PATH} (GB)", "target": f"<= {TARGET_PEAK_RSS_INT8_GB} (full size int8)", "value": max(int8),
                    "how": "max over sizes, warm-up images included" + ("" if full_size else " (tiny models)"),
                    "met": None if not full_size else max(int8) <= TARGET_PEAK_RSS_INT8_GB})
    if micro and micro.get("nms"):
        row = min(micro["nms"], key=lambda r: abs(r["masks"] - 200))
        out.append({"name": f"numba NMS speed-up at {row['masks']} masks", "target": f">= {TARGET_NMS_SPEEDUP}x", "value": row["speedup"],
                    "how": "measured", "met": row["speedup"] >= TARGET_NMS_SPEEDUP})
    for t in out:
        t["judged"] = "yes" if t["met"] else "NO" if t["met"] is not None else "–"
        if tiny and t["name"] in size_bound_targets(primary):
            t["met"], t["judged"] = None, NOT_MEANINGFUL_TINY
    return out


def size_bound_targets(primary: str) -> set[str]:
    """Targets whose goal holds for full-size models only (model-free kernels such as NMS are judged at any size)."""
    return {"reference / clon at 122 prompts", "reference / clon at 10 prompts", "clon total / floor",
            "clon image encoder / PyTorch sdpa's",
            "non-network share of clon total (%)", "decoder memory per prompt (GB)", f"peak RSS {primary} (GB)",
            f"peak RSS {INT8_PATH} (GB)"}
