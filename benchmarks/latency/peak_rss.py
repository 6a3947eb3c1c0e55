"""Peak memory of a whole command, step by step (a script, not a test).

    python -m clon.benchmarks.latency.peak_rss --out export_rss.json -- clon export objects/ --random-full --out full.clon

Runs the command, samples the resident set of its whole process tree every ``--interval`` seconds and
attributes each sample to the step the command last announced on stderr (a line starting with
``--step-prefix``, "[clon export]" by default). Prints the peak per step and writes them as JSON. The
kernel's own peak (``ru_maxrss`` of the command, what ``/usr/bin/time -v`` calls "Maximum resident set
size": the largest single process) is recorded too.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from clon import cli_args


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def tree_rss_gb(pid: int) -> float:
    """Resident set of ``pid`` and all its descendants (GB)."""
    todo, total = [pid], 0
    while todo:
        p = todo.pop()
        total += _rss_kb(p)
        todo.extend(_children(p))
    return total / 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, help="write the steps and peaks as JSON here")
    ap.add_argument("--interval", type=cli_args.positive_float(3600.0), default=0.2, help="seconds between samples (default 0.2)")
    ap.add_argument("--step-prefix", default="[clon export]", help="stderr lines that start a step")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command to measure")
    args = ap.parse_args(argv)
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("give the command to measure after --")
    if not args.interval > 0:
        ap.error(f"--interval must be > 0, got {args.interval}")
    t0 = time.perf_counter()
    try:
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, bufsize=1)
    except OSError as exc:
        print(f"peak_rss: cannot run {cmd[0]!r}: {exc.strerror}", file=sys.stderr)
        return 2
    steps: list[dict] = [{"step": "(start)", "t": 0.0, "peak_gb": 0.0}]
    lock = threading.Lock()

    def read_stderr():
        for line in proc.stderr:
            sys.stderr.write(line)
            if line.startswith(args.step_prefix):
                with lock:
                    steps.append({"step": line[len(args.step_prefix):].strip()[:160], "t": round(time.perf_counter() - t0, 1), "peak_gb": 0.0})

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        rss = tree_rss_gb(proc.pid)
        with lock:
            steps[-1]["peak_gb"] = max(steps[-1]["peak_gb"], round(rss, 3))
        time.sleep(args.interval)
    proc.returncode = os.waitstatus_to_exitcode(status)
    hwm_kb = usage.ru_maxrss  # Linux: KB, the largest of the child and its waited-for descendants
    reader.join(timeout=5)
    wall = time.perf_counter() - t0
    peak = max(s["peak_gb"] for s in steps)
    result = {"command": cmd, "returncode": proc.returncode, "wall_s": round(wall, 1), "peak_tree_rss_gb": peak,
              "max_rss_gb": round(hwm_kb / 1e6, 3), "interval_s": args.interval, "steps": steps}
    print(f"\npeak RSS (process tree, sampled every {args.interval} s): {peak:.2f} GB; max RSS of one process "
          f"{hwm_kb / 1e6:.2f} GB; {wall:.0f} s; exit {proc.returncode}")
    for s in steps:
        print(f"  {s['t']:7.1f} s  {s['peak_gb']:6.2f} GB  {s['step']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
