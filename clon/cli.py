"""The ``clon`` command: one subcommand per job, each registered by its stage's ``cli`` module.

Stage ``cli`` modules must import only the standard library and clon's torch-free code at import time
(heavy imports go inside the handlers), so ``clon --help`` and the runtime commands start fast and
never pull in torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from clon import __version__
from clon.errors import ClonError

STAGE_CLIS = (
    "clon.onboarding.cli",  # onboard
    "clon.export.cli",  # export, bundle inspect
    "clon.runtime.cli",  # detect, serve
    "clon.benchmarks.cli",  # synth, eval, ablate, bench
    "clon.robot.cli",  # robot ...
    "clon.demo",  # demo: the whole pipeline on the embedded sample set
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="clon",
        description="CLON: onboard CAD objects, export one bundle, detect them torch-free, pick them with an SO-101.",
    )
    parser.add_argument("--version", action="version", version=f"clon {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in STAGE_CLIS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ClonError as exc:
        print(f"clon: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("clon: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
