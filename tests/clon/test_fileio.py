"""`clon.fileio.DropBehindFile`: every byte lands in order, through short raw writes too, and what was written is
flushed and dropped from the page cache every ``DROP_BEHIND_BYTES`` instead of piling up as dirty pages."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np

from clon import fileio
from clon.fileio import DropBehindFile


def test_drop_behind_file_writes_every_byte_and_drops_what_it_wrote(tmp_path, monkeypatch):
    monkeypatch.setattr(fileio, "DROP_BEHIND_BYTES", 1000)
    dropped = []
    monkeypatch.setattr(os, "posix_fadvise", lambda fd, off, n, advice: dropped.append(advice), raising=False)
    data = np.random.default_rng(0).integers(0, 256, 10_000, dtype=np.uint8).tobytes()
    with DropBehindFile(tmp_path / "f") as f:
        for i in range(0, len(data), 700):
            assert f.write(data[i:i + 700]) == len(data[i:i + 700])
    assert (tmp_path / "f").read_bytes() == data
    assert len(dropped) == 7  # every second 700-byte write passes 1000 bytes since the last drop: writes 2, 4, ... 14
    assert set(dropped) == {os.POSIX_FADV_DONTNEED}


class _ShortRaw(io.FileIO):
    """A raw file that takes at most 3 bytes a call, as a raw write may."""

    calls: list[int] = []

    def write(self, b) -> int:
        self.calls.append(len(b))
        return super().write(bytes(b)[:3])


class _ShortDropBehind(DropBehindFile, _ShortRaw):
    pass


def test_short_raw_writes_are_completed(tmp_path):
    with _ShortDropBehind(tmp_path / "f") as f:
        assert f.write(b"0123456789") == 10
    assert (tmp_path / "f").read_bytes() == b"0123456789" and _ShortRaw.calls == [10, 7, 4, 1]


def test_a_zip_written_through_it_reads_back(tmp_path, monkeypatch):
    monkeypatch.setattr(fileio, "DROP_BEHIND_BYTES", 4096)
    payload = os.urandom(50_000)
    with DropBehindFile(tmp_path / "z.zip") as out, zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as zf:
        with zf.open("a", "w", force_zip64=True) as f:
            f.write(payload)
        zf.writestr("b", b"tail")
    with zipfile.ZipFile(tmp_path / "z.zip") as zf:
        assert zf.read("a") == payload and zf.read("b") == b"tail" and zf.testzip() is None
