"""The command-level peak-RSS probe attributes memory to the step that used it."""

import json
import sys

from clon.benchmarks.latency import peak_rss

PROGRAM = """
import sys, time
import numpy as np
print("[clon export] small step", file=sys.stderr, flush=True)
time.sleep(0.5)
print("[clon export] big step", file=sys.stderr, flush=True)
a = np.ones(300_000_000 // 8)
time.sleep(0.8)
del a
print("[clon export] after", file=sys.stderr, flush=True)
time.sleep(0.5)
"""


def test_peaks_per_step_and_the_kernel_peak(tmp_path, capsys):
    out = tmp_path / "rss.json"
    assert peak_rss.main(["--out", str(out), "--interval", "0.05", "--", sys.executable, "-c", PROGRAM]) == 0
    res = json.loads(out.read_text())
    steps = {s["step"]: s["peak_gb"] for s in res["steps"]}
    assert list(steps) == ["(start)", "small step", "big step", "after"]
    assert steps["big step"] > steps["small step"] + 0.25
    assert steps["after"] < steps["big step"] - 0.2
    assert res["max_rss_gb"] >= res["peak_tree_rss_gb"] - 0.01 and res["returncode"] == 0
    assert "big step" in capsys.readouterr().out


def test_a_failing_or_missing_command_is_reported(tmp_path, capsys):
    assert peak_rss.main(["--", sys.executable, "-c", "raise SystemExit(3)"]) == 1
    assert peak_rss.main(["--", str(tmp_path / "no-such-program")]) == 2
    assert "cannot run" in capsys.readouterr().err
