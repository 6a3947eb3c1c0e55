#!/usr/bin/env bash
# Full-size clon bench under the CUDA execution provider: parity of the paths + latency + GPU memory.
# NEVER run in CI. Needs a CUDA machine with onnxruntime-gpu and a CUDA build of torch installed
# (the CPU venv of this repo has neither); everything else is the same `clon bench` as on CPU.
#
#   SIZES=2,8,30 REPEATS=3 benchmarks/gpu_check.sh          # writes benchmarks/results/gpu_full/
#
# Random full-size weights: timings are real, detections are not.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python}
SIZES=${SIZES:-2,8,30}            # IC-BIN, LM-O, T-LESS sizes (10, 34, 122 prompts)
REPEATS=${REPEATS:-3}
WORKDIR=${WORKDIR:-/tmp/clon-bench-gpu}
OUT=${OUT:-benchmarks/results/gpu_full}
PRECISIONS=${PRECISIONS:-fp32,fp16}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || { echo "gpu_check: no NVIDIA GPU (nvidia-smi failed)" >&2; exit 3; }
$PY - <<'PY' || exit 3
import sys
import onnxruntime as ort
import torch
missing = []
if "CUDAExecutionProvider" not in ort.get_available_providers():
    missing.append(f"onnxruntime {ort.__version__} has no CUDAExecutionProvider (pip install onnxruntime-gpu)")
if not torch.cuda.is_available():
    missing.append(f"torch {torch.__version__} has no CUDA (install a CUDA build of torch)")
if missing:
    sys.exit("gpu_check: " + "; ".join(missing))
print("gpu_check: onnxruntime", ort.__version__, "torch", torch.__version__, torch.cuda.get_device_name(0))
PY

$PY -m clon bench --random-full --provider cuda --sizes "$SIZES" --repeats "$REPEATS" --warmup 1 \
    --precisions "$PRECISIONS" --workdir "$WORKDIR" --out "$OUT"

# Parity across paths: same weights, image and threshold must give the same proposals on the ORT-CUDA,
# torch-decomposed and per-prompt reference paths (fp32); a mismatch means a provider numerics problem.
$PY - "$OUT/bench.json" <<'PY'
import json, sys
rep = json.load(open(sys.argv[1]))
rows = {(r["path"], r["objects"]): r["counts"] for r in rep["rows"]}
bad = []
for n in rep["config"]["sizes"]:
    got = {p: (rows[(p, n)].get("proposals"), rows[(p, n)].get("proposals_nms")) for p in ("clon-fp32", "torch", "reference") if (p, n) in rows}
    print(f"{n} objects: proposals (before, after NMS) per path: {got}")
    if len(set(got.values())) > 1:
        bad.append(n)
for t in rep["targets"]:
    print(f"target {t['name']}: {t['value']} ({t['how']}) goal {t['target']} met={t['met']}")
sys.exit(f"gpu_check: paths disagree on proposals at sizes {bad}" if bad else 0)
PY
