"""`clon` subcommands of the benchmarks stage (placeholder until the stage registers its commands)."""

from __future__ import annotations


def register(sub) -> None:
    """Add this stage's subcommands to the top-level parser."""
