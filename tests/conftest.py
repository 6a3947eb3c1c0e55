"""Shared pytest fixtures. Keep each fixture small and documented; heavy imports go inside fixtures."""

from __future__ import annotations

import os
import tempfile

import pytest


def pytest_configure(config):
    """Bundle extractions of the whole run go to a fresh temp folder, never the user's ~/.cache/clon
    (subprocesses inherit it)."""
    config._clon_cache = os.environ["CLON_CACHE"] = tempfile.mkdtemp(prefix="clon-test-cache-")


def pytest_unconfigure(config):
    import shutil

    shutil.rmtree(getattr(config, "_clon_cache", ""), ignore_errors=True)


# ------------------------------------------------------------------------------------------- export
@pytest.fixture(scope="session")
def tiny_models():
    """Tiny random-weight SAM 3 + DINOv3 (real architectures), built once per test session (~3 s)."""
    from clon.export.models import build_random_dinov3, build_random_sam3

    return build_random_sam3("tiny"), build_random_dinov3("tiny")


@pytest.fixture(scope="session")
def tiny_export(tiny_models, tmp_path_factory):
    """The five tiny fp32 graphs + tokenizer.json (``ExportedGraphs``), exported once per session (~35 s).

    A small attention chunk (16 of 64 tokens) so the chunked-attention path is exercised.
    """
    from clon.export.graphs import export_all

    sam3, dinov3 = tiny_models
    return export_all(sam3, dinov3, tmp_path_factory.mktemp("tiny_export"), precision="fp32", attn_chunk=16,
                      verbose=False)


@pytest.fixture(scope="session")
def tiny_sessions(tiny_export):
    """onnxruntime sessions of the tiny graphs (2 threads, as on the target CPU)."""
    from clon.runtime.sessions import SessionOptions, make_session

    opts = SessionOptions(threads=2)
    return {name: make_session(path, opts) for name, path in tiny_export.graphs.items()}


def _header_only_png(w: int, h: int, colour: int = 0, bits: int = 16) -> bytes:
    """A PNG that declares w x h and holds no pixel data: what a decompression bomb looks like to a
    header check (colour 0 = grey, 2 = RGB; bits 8 or 16)."""
    import zlib

    ihdr = w.to_bytes(4, "big") + h.to_bytes(4, "big") + bytes([bits, colour, 0, 0, 0])
    chunk = lambda kind, data: len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b"")


@pytest.fixture
def header_only_png():
    return _header_only_png


@pytest.fixture
def no_decode(monkeypatch):
    """Fail the test if anything reaches OpenCV's decoder or numpy's .npy loader."""
    import cv2
    import numpy as np

    for mod, name in ((cv2, "imdecode"), (cv2, "imread"), (np, "load"), (np, "fromfile")):
        monkeypatch.setattr(mod, name, lambda *a, _n=name, **k: pytest.fail(f"{_n} called before the header was checked"))
