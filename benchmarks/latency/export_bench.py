"""Export benchmark (a script, not a test): export random-weight SAM 3 + DINOv3, report file sizes,
export time, per-graph CPU time and the decoder's memory per prompt (lean vs eager attention).

    python -m clon.benchmarks.latency.export_bench --random full --out /tmp/clon-bench   # minutes, ~10 GB RAM
    python -m clon.benchmarks.latency.export_bench --random mid  --compare-attention     # decoder memory at g = 36

Every timing/memory number runs in a fresh spawned process (peak RSS = VmHWM of that process), so
graphs do not share an allocator arena and each peak is that graph's own. Random weights: the numbers
are latency/memory only.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

from clon import cli_args


def _rss_mb(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def _feeds(graph: str, meta: dict, n: int):
    import numpy as np

    rng = np.random.default_rng(0)
    g, d, s = meta["grid"], meta["hidden"], meta["size"]
    f = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    mask = np.ones((n, 32), np.int64)
    mask[:, 8:] = 0
    if graph == "sam3_vision":
        return {"pixel_values": f(1, 3, s, s)}
    if graph == "sam3_text":
        return {"input_ids": rng.integers(2, 200, (n, 32)).astype(np.int64), "attention_mask": mask}
    if graph == "sam3_decoder":
        return {"fpn_2": f(1, d, g, g), "pos_2": f(1, d, g, g), "text_features": f(n, 32, d), "text_mask": mask}
    if graph == "sam3_mask":  # one prompt, n kept queries
        return {"fpn_0": f(1, d, 4 * g, 4 * g), "fpn_1": f(1, d, 2 * g, 2 * g), "memory": f(1, g * g, d),
                "text_features": f(1, 32, d), "text_mask": mask[:1], "queries": f(1, n, d)}
    return {"pixel_values": f(n, 3, 224, 224)}


def _measure(args, q):
    path, graph, meta, n, threads, repeats = args
    from clon.runtime.sessions import SessionOptions, make_session

    sess = make_session(path, SessionOptions(threads=threads))
    feeds = _feeds(graph, meta, n)
    sess.run(None, feeds)  # warm-up (allocations, kernel selection)
    base = _rss_mb("VmRSS")
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sess.run(None, feeds)
        times.append(time.perf_counter() - t)
    q.put({"seconds": min(times), "rss_before_mb": base, "peak_mb": _rss_mb("VmHWM")})


def measure(path, graph, meta, n, threads=2, repeats=1) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_measure, args=((str(path), graph, meta, n, threads, repeats), q))
    p.start()
    p.join()
    if p.exitcode != 0:
        return {"error": f"exit code {p.exitcode} (out of memory?)"}
    return q.get()


def _size_mb(path: Path) -> float:
    data = path.with_name(path.name + ".data")
    return (path.stat().st_size + (data.stat().st_size if data.exists() else 0)) / 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--random", choices=("tiny", "mid", "full"), default="full", help="model sizes (default full)")
    ap.add_argument("--out", default="/tmp/clon-export-bench", help="where the graphs are written")
    ap.add_argument("--precision", choices=("fp32", "fp16", "int8"), default="fp32")
    ap.add_argument("--threads", type=cli_args.threads(), default=2, help="onnxruntime intra-op threads (default 2)")
    ap.add_argument("--prompts", default="1,4", help="decoder batch sizes to time, comma separated")
    ap.add_argument("--compare-attention", action="store_true",
                    help="also export the decoder with unchunked, unfused attention and compare memory per prompt")
    ap.add_argument("--attention", choices=("fused", "chunked"), default="fused", help="attention of the exported graphs")
    ap.add_argument("--attn-chunk", type=cli_args.positive_int(1 << 16), default=None,
                    help="query rows per chunk in the DETR encoder self-attention (default: the exporter's 1024)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)

    from clon.export.models import build_random_dinov3, build_random_sam3
    from clon.export.graphs import export_all
    from clon.export.attention import exporting
    from clon.export.sam3_onnx import Sam3DecoderGraph, DECODER_INPUTS, DECODER_OUTPUTS, example_inputs, export_graph

    out = Path(args.out)
    t0 = time.perf_counter()
    sam3 = build_random_sam3(args.random)
    dinov3 = build_random_dinov3("full" if args.random == "full" else "tiny")
    build_s = time.perf_counter() - t0
    print(f"built random {args.random} models in {build_s:.1f} s", file=sys.stderr)
    t0 = time.perf_counter()
    chunk = {} if args.attn_chunk is None else {"attn_chunk": args.attn_chunk}
    ex = export_all(sam3, dinov3, out, precision=args.precision, attention=args.attention, **chunk)
    export_s = time.perf_counter() - t0
    meta = {"size": sam3.info["image_size"], "grid": sam3.info["image_size"] // sam3.info["patch_size"],
            "hidden": sam3.info["hidden_size"]}
    res = {"random": args.random, "precision": args.precision, "attention": args.attention, "threads": args.threads, "build_s": build_s,
           "export_s": export_s, "export_s_per_graph": ex.export_seconds,
           "params": {"sam3": sam3.info["params"], "dinov3": dinov3.info["params"]},
           "size_mb": {n: _size_mb(p) for n, p in ex.graphs.items()}, "runs": {}}
    plan = [("sam3_vision", 1), ("sam3_text", 8), ("sam3_mask", 10), ("dinov3", 1), ("dinov3", 16)]
    plan += [("sam3_decoder", int(n)) for n in args.prompts.split(",")]
    graphs = dict(ex.graphs)
    if args.compare_attention:
        pdim = _dim()
        with exporting("chunked", None):
            eager = export_graph(Sam3DecoderGraph(sam3.model).eval(),
                                 [example_inputs(sam3.model)[k] for k in DECODER_INPUTS],
                                 out / "eager" / "sam3_decoder.onnx", DECODER_INPUTS, DECODER_OUTPUTS,
                                 {"fpn_2": None, "pos_2": None, "text_features": {0: pdim}, "text_mask": {0: pdim}},
                                 {"clon.graph": "sam3_decoder"})
        graphs["sam3_decoder_eager"] = eager
        plan += [("sam3_decoder_eager", int(n)) for n in args.prompts.split(",")]
    del sam3, dinov3
    for graph, n in plan:
        kind = "sam3_decoder" if graph.startswith("sam3_decoder") else graph
        r = measure(graphs[graph], kind, meta, n, args.threads)
        res["runs"][f"{graph}[{n}]"] = r
        print(f"{graph:20s} n={n:<3d} " + ("  ".join(f"{k}={v:.2f}" for k, v in r.items() if isinstance(v, float))
                                          or r.get("error", "")), file=sys.stderr, flush=True)
    for g in ("sam3_decoder", "sam3_decoder_eager"):
        ns = sorted(int(n) for n in args.prompts.split(","))
        a, b = res["runs"].get(f"{g}[{ns[0]}]", {}), res["runs"].get(f"{g}[{ns[-1]}]", {})
        if len(ns) > 1 and "peak_mb" in a and "peak_mb" in b:
            res[f"{g}_mb_per_prompt"] = (b["peak_mb"] - a["peak_mb"]) / (ns[-1] - ns[0])
            res[f"{g}_s_per_prompt"] = (b["seconds"] - a["seconds"]) / (ns[-1] - ns[0])
    print(json.dumps(res, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


def _dim():
    from torch.export import Dim

    return Dim("P", min=1, max=4096)


if __name__ == "__main__":
    raise SystemExit(main())
