"""The ViT layer's four fp32 matrix products (5184 tokens, width 1024, MLP 4096): onnxruntime's Gemm (MLAS)
against torch.nn.functional.linear (the CPU wheel's BLAS), interleaved in one process, 1 and 2 threads.
A record script, not a test: prints one line per shape and the per-layer sum."""
import sys, time
import numpy as np, onnxruntime as ort, torch
from onnx import TensorProto, helper, numpy_helper

SHAPES = {"qkv": (5184, 1024, 3072), "proj": (5184, 1024, 1024), "fc1": (5184, 1024, 4096), "fc2": (5184, 4096, 1024)}


def gemm_session(w, b, threads):
    n, k = w.shape
    g = helper.make_graph([helper.make_node("Gemm", ["x", "w", "b"], ["y"], transB=1)], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["M", k])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["M", n])],
                          [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")])
    so = ort.SessionOptions(); so.intra_op_num_threads = threads
    return ort.InferenceSession(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString(), so,
                                providers=["CPUExecutionProvider"])


def main(rounds=7):
    print(f"onnxruntime {ort.__version__}, torch {torch.__version__}; median of {rounds - 1} interleaved rounds after 1")
    for threads in (2, 1):
        torch.set_num_threads(threads)
        tot = {"ort": 0.0, "torch": 0.0}
        for name, (m, k, n) in SHAPES.items():
            rng = np.random.default_rng(0)
            x = rng.standard_normal((m, k), np.float32); w = 0.02 * rng.standard_normal((n, k), np.float32)
            b = np.zeros(n, np.float32)
            s = gemm_session(w, b, threads); tx, tw, tb = map(torch.from_numpy, (x, w, b))
            t = {"ort": [], "torch": []}
            with torch.inference_mode():
                for _ in range(rounds):
                    t0 = time.perf_counter(); s.run(None, {"x": x}); t["ort"].append(time.perf_counter() - t0)
                    t0 = time.perf_counter(); torch.nn.functional.linear(tx, tw, tb); t["torch"].append(time.perf_counter() - t0)
            med = {key: float(np.median(v[1:])) for key, v in t.items()}
            for key in tot:
                tot[key] += med[key]
            gf = 2 * m * k * n / 1e9
            print(f"threads {threads} {name} {m}x{k}x{n}: onnxruntime {med['ort'] * 1e3:.1f} ms ({gf / med['ort']:.0f} GFLOP/s), "
                  f"torch {med['torch'] * 1e3:.1f} ms ({gf / med['torch']:.0f} GFLOP/s), ratio {med['ort'] / med['torch']:.2f}", flush=True)
        print(f"threads {threads} one ViT layer's products: onnxruntime {tot['ort'] * 1e3:.0f} ms, torch {tot['torch'] * 1e3:.0f} ms "
              f"(x 32 layers: {32 * tot['ort']:.1f} s vs {32 * tot['torch']:.1f} s)", flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 7)
