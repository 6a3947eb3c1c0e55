"""clon.benchmarks: rendered BOP scenes, the BOP AP evaluator, ablations, latency/memory benchmarks."""
