"""Atomic file writes: a temp file in the same folder, then a rename, so a crash or a full disk never
leaves a half-written file that looks complete.

Temp files are named ``.NAME.XXXXXXXX.tmp`` next to the target ``NAME`` (``XXXXXXXX``: mkstemp's random
part). A process killed mid-write leaves one behind; :func:`remove_stale_temps` deletes those of a
target (or of a whole folder) that are older than the running process, so a concurrent writer's temp
file is never touched. The finished file gets the mode a plain ``open()`` would give it
(``0o666 & ~umask``), not mkstemp's 0600, so a bundle copied to a robot is readable by its service user.

:func:`check_output_file` / :func:`check_output_dir` let a command refuse a bad ``--out`` before it
spends minutes computing what it would write there.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

from clon.errors import ClonError

_TMP_RAND = r"[a-z0-9_]{8}"  # tempfile's random part
_TMP_SUFFIXES = (".tmp", ".tmp.arrays")  # .tmp.arrays: the array member a bundle writer stages beside its temp zip


class FileWriteError(ClonError, OSError):
    """A file or folder could not be written (also an ``OSError``, for callers that catch those)."""


def process_start_time(pid: int | str = "self") -> float | None:
    """Wall-clock start of process ``pid`` (Linux /proc), None where /proc cannot tell (gone, other OS)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        ticks = int(fields[19])  # field 22 (starttime) counted from field 3
        with open("/proc/stat", "rb") as f:
            btime = next(int(line.split()[1]) for line in f if line.startswith(b"btime "))
        return btime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def _process_start_time() -> float:
    """Wall-clock start of this process (Linux /proc), else the time this module was imported."""
    start = process_start_time()
    return time.time() if start is None else start


PROCESS_START = _process_start_time() - 1.0  # btime has 1 s resolution: never call our own files stale


def current_umask() -> int:
    """The process umask, read without changing it where /proc allows (os.umask is set-and-return)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _temp_pattern(name: str | None) -> re.Pattern:
    stem = re.escape(name) if name is not None else r".+"
    return re.compile(rf"^\.{stem}\.{_TMP_RAND}(?:{'|'.join(re.escape(s) for s in _TMP_SUFFIXES)})$")


def remove_stale_temps(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Delete our leftover temp files in ``folder`` (of target ``name`` only, if given).

    Only regular files matching ``.NAME.XXXXXXXX.tmp`` (or ``.tmp.arrays``) last modified before this
    process started are removed, so a temp file another live writer is filling is left alone.
    """
    folder = Path(folder)
    pat = _temp_pattern(name)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for e in entries:
        if not pat.match(e.name):
            continue
        try:
            if e.is_file(follow_symlinks=False) and e.stat(follow_symlinks=False).st_mtime < PROCESS_START:
                os.unlink(e.path)
                removed.append(Path(e.path))
        except OSError:
            pass  # gone already, or not ours to delete
    return removed


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_parent(path: Path, flag: str) -> None:
    anc = _nearest_existing(path.parent)
    if not anc.is_dir():
        raise FileWriteError(f"{flag} {path}: cannot create it, {anc} is a file, not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise FileWriteError(f"{flag} {path}: cannot create it, folder {anc} is not writable")


def check_output_file(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Refuse an output *file* path that is a folder or cannot be created; returns it as a Path."""
    path = Path(path)
    if path.is_dir():
        raise FileWriteError(f"{flag} {path}: is a folder, expected a file path (e.g. {path / 'out.json'})")
    _check_parent(path, flag)
    return path


def check_output_dir(path: str | os.PathLike, flag: str = "--out") -> Path:
    """Refuse an output *folder* path that is a file or cannot be created; returns it as a Path."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise FileWriteError(f"{flag} {path}: is a file, expected a folder")
    if not path.exists():
        _check_parent(path, flag)
    elif not os.access(path, os.W_OK | os.X_OK):
        raise FileWriteError(f"{flag} {path}: folder is not writable")
    return path


def _write_error(path: Path, exc: OSError) -> FileWriteError:
    if isinstance(exc, FileWriteError):
        return exc
    if path.is_dir():
        why = "it is a folder, expected a file path"
    else:
        anc = _nearest_existing(path.parent)
        why = f"{anc} is a file, not a folder" if not anc.is_dir() else (exc.strerror or str(exc))
    err = FileWriteError(f"cannot write {path}: {why}")
    err.errno = exc.errno
    return err


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, clean_stale: bool = True) -> Iterator[Path]:
    """Yield a temp path next to ``path``; on success it gets ``0o666 & ~umask`` and replaces ``path``.

    On an exception the temp file is removed and nothing changes at ``path``. OS errors (folder
    where a file is expected, a file where a folder is expected, permissions, full disk) become a
    one-line :class:`FileWriteError`. ``clean_stale`` first removes leftover temps of the same
    target from killed runs (a folder scan; pass False when the owner cleaned the folder already).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if clean_stale:
            remove_stale_temps(path.parent, path.name)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
    except OSError as exc:
        raise _write_error(path, exc) from None
    tmp = Path(tmp)
    try:
        yield tmp  # errors of the caller's own work pass through unchanged
        try:
            os.chmod(tmp, 0o666 & ~current_umask())
            os.replace(tmp, path)
        except OSError as exc:
            raise _write_error(path, exc) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def write_bytes_atomic(path: str | os.PathLike, data: bytes, clean_stale: bool = True) -> Path:
    path = Path(path)
    with atomic_output(path, clean_stale=clean_stale) as tmp:
        try:
            with open(tmp, "wb") as f:
                f.write(data)
        except OSError as exc:  # e.g. a full disk
            raise _write_error(path, exc) from None
    return path


def write_text_atomic(path: str | os.PathLike, text: str, clean_stale: bool = True) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"), clean_stale=clean_stale)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2, clean_stale: bool = True) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=indent, ensure_ascii=False) + "\n", clean_stale=clean_stale)


def write_image_atomic(path: str | os.PathLike, bgr) -> Path:
    """Encode a BGR (OpenCV order) image by the file's extension (default .png) and write it atomically."""
    import cv2

    ext = Path(path).suffix or ".png"
    ok, buf = cv2.imencode(ext, bgr)
    if not ok:
        raise ValueError(f"cannot encode an image as {ext!r} for {path}")
    return write_bytes_atomic(path, buf.tobytes())


class DuplicateKeyError(ValueError):
    """A JSON object names one key twice: ``json`` would silently keep the last value."""


def _refuse_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise DuplicateKeyError(f"duplicate key {key!r}")
        out[key] = value
    return out


def loads_json_strict(text: str | bytes) -> Any:
    """``json.loads`` that refuses a key given twice in one object (a ``ValueError``, like a syntax error),
    so a hand-edited calibration or manifest never means something other than what it shows."""
    return json.loads(text, object_pairs_hook=_refuse_duplicate_keys)


DROP_BEHIND_BYTES = 64 << 20


class DropBehindFile(io.FileIO):
    """A file for multi-GB streamed writes (a bundle, its extracted graphs) that flushes what it has written
    and drops it from the page cache every ``DROP_BEHIND_BYTES``. Growing the page cache by gigabytes of
    dirty pages costs the kernel far more than the copy itself: on this project's VM, 2 GB written took 21 s
    (20 s of it system time) buffered and 1.4 s dropping behind. The same few pages are reused instead."""

    def __init__(self, path: str | os.PathLike, mode: str = "w+b") -> None:
        super().__init__(path, mode)
        self._unsynced = 0

    def write(self, data) -> int:
        view = memoryview(data).cast("B")
        done = 0
        while done < len(view):  # a raw write may be short; the callers (zipfile) expect every byte written
            done += super().write(view[done:])
        self._unsynced += done
        if self._unsynced >= DROP_BEHIND_BYTES:
            self.drop_behind()
        return done

    def drop_behind(self) -> None:
        getattr(os, "fdatasync", os.fsync)(self.fileno())
        if hasattr(os, "posix_fadvise"):  # Linux; elsewhere the pages stay cached, which is only slower
            os.posix_fadvise(self.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
        self._unsynced = 0


def hash_file(h, path: str | os.PathLike, chunk: int = 1 << 22):
    """Feed a file's bytes to the hash object ``h`` in chunks (a bundle member can be gigabytes)."""
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h


def file_sha256(path: str | os.PathLike) -> str:
    return hash_file(hashlib.sha256(), path).hexdigest()
