"""The engine gate's report for OpenVINO bf16 with the SAM 3 decoder in fp32 (what ``--engine auto`` gates as
``openvino-bf16-mixed`` when bf16 fails on the decoder only).

    python benchmarks/results/cpu_full/mixed_precision/check_mixed.py OUT.json BUNDLE
"""

import json
import sys
import time

from clon.artifacts.bundle import read_bundle
from clon.runtime.engine_check import check_engine
from clon.runtime.sessions import SessionOptions

if __name__ == "__main__":
    out, path = sys.argv[1], sys.argv[2]
    t = time.perf_counter()
    report = check_engine(read_bundle(path), SessionOptions(threads=2, engine="openvino", compute="bf16",
                                                            fp32_graphs=("sam3_decoder",)))
    report["wall_s"] = time.perf_counter() - t
    with open(out, "w") as f:
        json.dump(report, f, indent=1, default=str)
    print(report["verdict"], report["seconds"], report["seconds_fp32"], report["wall_s"])
