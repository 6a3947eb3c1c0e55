"""Prepare (random weights): build the models, export the graphs, write the benchmark bundles."""

from __future__ import annotations

import time
from pathlib import Path

from clon.benchmarks.latency.constants import RANDOM_NOTE, prompts_for
from clon.benchmarks.latency.variants import session_options
from clon.benchmarks.latency.progress import progress
from clon.benchmarks.latency.synthetic import write_bench_bundle


def prepare_random(spec: dict) -> dict:
    """Build random SAM 3 + DINOv3 (kind, seed), export every graph once (fp32) and convert to the other
    precisions, and write one benchmark bundle per precision. Runs in its own process."""
    from clon.export.models import build_random_dinov3, build_random_sam3
    from clon.export.graphs import export_all, preprocessing_metadata
    from clon.export.quantize import convert_graph

    work = Path(spec["workdir"])
    kind, seed, n_objects = spec["random"], int(spec.get("seed", 0)), int(spec["n_objects"])
    t0 = time.perf_counter()
    progress(f"building {kind} random-weight SAM 3 and DINOv3 (seed {seed}; {RANDOM_NOTE})")
    sam3 = build_random_sam3(kind, seed)
    dino = build_random_dinov3(kind, seed)
    model_info = {"sam3": sam3.info, "dinov3": dino.info}
    prep = preprocessing_metadata(sam3, dino)
    t1 = time.perf_counter()
    progress(f"exporting ONNX graphs to {work / 'graphs'}")
    exported = export_all(sam3, dino, work / "graphs", precision="fp32", verbose=True)
    del sam3, dino
    t2 = time.perf_counter()
    options = session_options(spec)
    bundles, seconds = {}, {"build_models": t1 - t0, "export": t2 - t1}
    for precision in spec["precisions"]:
        t = time.perf_counter()
        graphs = exported.graphs if precision == "fp32" else {
            name: convert_graph(path, work / "graphs" / precision / "models" / path.name, precision)
            for name, path in exported.graphs.items()}
        out = work / f"bench-{kind}-{n_objects}obj-{precision}.clon"
        progress(f"writing benchmark bundle {out.name} ({n_objects} objects, {prompts_for(n_objects)} prompts)")
        write_bench_bundle(out, graphs, exported.tokenizer, n_objects, model_info, prep, precision, seed, options)
        bundles[precision] = str(out)
        seconds[f"bundle_{precision}"] = time.perf_counter() - t
    return {"key": spec["key"], "bundles": bundles, "seconds": seconds, "model_info": model_info}
