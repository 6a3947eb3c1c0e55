"""The SAM 3 image encoder, fp32, interleaved in one process on the same input: onnxruntime (clon's
sam3_vision.onnx, no mmap threshold so PyTorch is not slowed by it), PyTorch sdpa (the export's vision
module, inference_mode, all cores) and OpenVINO f32 on the same graph. A record script, not a test:

    python benchmarks/results/cpu_full/encoder_interleaved.py WORKDIR/graphs/fp32/models/sam3_vision.onnx

Output of the committed run: encoder_interleaved.txt (full-size random weights, seed 0)."""
import sys
import time

import numpy as np
import openvino as ov
import torch

from clon.export import models
from clon.export.sam3_onnx import Sam3VisionGraph
from clon.runtime.sessions import SessionOptions, make_session

P = sys.argv[1]
x = np.random.default_rng(0).uniform(-1, 1, (1, 3, 1008, 1008)).astype(np.float32)
s = make_session(P, SessionOptions(release_buffers=False))
core = ov.Core()
r = core.compile_model(core.read_model(P), "CPU", {"INFERENCE_PRECISION_HINT": "f32", "PERFORMANCE_HINT": "LATENCY"}).create_infer_request()
sam3 = models.build_random_sam3("full", 0)
sam3.model.set_attn_implementation("sdpa")
g = Sam3VisionGraph(sam3.model).eval()
tx = torch.from_numpy(x)
runs = {"ort": lambda: s.run(None, {"pixel_values": x}), "torch_sdpa": lambda: g(tx), "ov_f32": lambda: r.infer({0: x})}
res = {k: [] for k in runs}
with torch.inference_mode():
    for k, f in runs.items():
        f()
    for i in range(4):
        for k, f in runs.items():
            t = time.perf_counter()
            f()
            res[k].append(time.perf_counter() - t)
        print(i, {k: round(v[-1], 2) for k, v in res.items()}, flush=True)
print({k: (round(float(np.median(v)), 2), [round(t, 2) for t in v]) for k, v in res.items()}, "torch threads", torch.get_num_threads())
