"""argparse ``type=`` validators shared by every ``clon`` command.

A numeric option outside what can work is refused while the command line is parsed: argparse prints
``clon CMD: error: argument --OPT: expected ..., got '...'`` and exits 2, before any bundle, model or
dataset is loaded. NaN and infinities are never accepted (``float('nan')`` passes every ``<`` test).
Standard library only: every stage's ``cli`` module imports this at start-up.
"""

from __future__ import annotations

import argparse
import math
import os
from typing import Callable

# intra-op threads beyond a few per core only add per-thread arenas and stacks (onnxruntime, OpenMP, numba):
# `--threads 100000` grew to 16 GB without running any faster
THREADS_PER_CORE = 4
MAX_PORT = 65535  # RFC 793: 16-bit port numbers; 0 asks the OS for any free port
MAX_SEED = 2**32 - 1  # numpy.random.RandomState / torch.manual_seed both accept [0, 2**32)
MAX_ID = 2**31 - 1  # BOP scene / image / object ids: non-negative integers (bop_toolkit writes them as int32)


def cores() -> int:
    return os.cpu_count() or 1


def max_threads() -> int:
    return THREADS_PER_CORE * cores()


def _fmt(v: float) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def int_range(lo: int, hi: int, what: str = "an integer", note: str = "") -> Callable[[str], int]:
    """``type=`` for an integer in [lo, hi]."""

    def parse(text: str) -> int:
        try:
            v = int(str(text).strip())
        except ValueError:  # also a number past Python's int-string digit limit
            v = None
        if v is None or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"expected {what} from {lo} to {hi}{note}, got {str(text)[:40]!r}")
        return v

    parse.__name__ = "integer"
    return parse


def float_range(lo: float, hi: float, lo_open: bool = False, hi_open: bool = False,
                what: str = "a finite number") -> Callable[[str], float]:
    """``type=`` for a finite float in the interval from lo to hi (each end open or closed)."""
    span = f"{'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}{')' if hi_open else ']'}"

    def parse(text: str) -> float:
        try:
            v = float(str(text).strip())
        except (ValueError, OverflowError):
            v = math.nan
        ok = math.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"expected {what} in {span}, got {str(text)[:40]!r}")
        return v

    parse.__name__ = "number"
    return parse


def positive_int(hi: int) -> Callable[[str], int]:
    return int_range(1, hi)


def non_negative_int(hi: int) -> Callable[[str], int]:
    return int_range(0, hi)


def positive_float(hi: float) -> Callable[[str], float]:
    return float_range(0.0, hi, lo_open=True)


def threads() -> Callable[[str], int]:
    """``type=`` for ``--threads``: 1 to ``THREADS_PER_CORE`` x this machine's cores."""
    n = cores()
    return int_range(1, max_threads(), what="a thread count", note=f" ({THREADS_PER_CORE} x the {n} cores)")


probability = float_range(0.0, 1.0)  # SAM 3 scores sigmoid(logit) * sigmoid(presence), IoU thresholds
port = int_range(0, MAX_PORT, what="a TCP port")
seed = int_range(0, MAX_SEED, what="a seed")
bop_id = int_range(0, MAX_ID, what="a BOP id")
