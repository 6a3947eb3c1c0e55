"""Bounded decoding of untrusted bytes: read what a file *declares* before decompressing any of it.

* Images: width, height, channels and bit depth from the format's own header (PNG IHDR, JPEG SOFn,
  TIFF first IFD, BMP info header, WebP VP8/VP8L/VP8X), so a 1 MB PNG declaring 20000 x 20000 is
  refused before OpenCV allocates 1.2 GB. The parsers are ``clon.decode_check``'s, shared with every
  file reader (depth, masks, templates); formats without a parser there are refused, not guessed.
* npz: the zip central directory (size, member names, compression, uncompressed sizes) and each
  member's ``.npy`` header (shape, dtype) are checked before any array data is inflated; object,
  structured and pickled arrays are refused.

Every refusal is an ``InputError`` naming what was declared and the limit.
"""

from __future__ import annotations

import io
import math
import struct
import zipfile
import zlib
from dataclasses import dataclass

import numpy as np

from clon import decode_check as _dc
from clon.decode_check import ImageHeader
from clon.runtime.inputs import InputError


def image_header(data: bytes, name: str) -> ImageHeader:
    """What the encoded image declares (``clon.decode_check.image_header``); ``InputError`` when unreadable."""
    return _dc.image_header(data, name, InputError)


def check_image_header(hdr: ImageHeader, name: str, max_pixels: int, **check) -> ImageHeader:
    """Refuse, before decoding, what could not pass ``check_rgb`` or would decode to too much memory."""
    return _dc.check_image_header(hdr, name, max_pixels, InputError, **check)


# ----------------------------------------------------------------------------------------------------
# npz
# ----------------------------------------------------------------------------------------------------

MAX_NPZ_DIRECTORY_BYTES = 64 * 1024  # a handful of members; bounds the ZipInfo objects zipfile builds
_EOCD = b"PK\x05\x06"  # APPNOTE.TXT 4.3.16 end of central directory record (22 bytes + comment)


@dataclass(frozen=True)
class NpyMember:
    key: str  # member name without ".npy"
    info: zipfile.ZipInfo
    shape: tuple[int, ...]
    fortran_order: bool
    dtype: np.dtype
    data_offset: int  # bytes of magic + header before the array data

    @property
    def nbytes(self) -> int:
        return math.prod(self.shape) * self.dtype.itemsize


def _central_directory_size(data: bytes, name: str) -> int:
    # the same search zipfile._EndRecData does: record at the very end, else within the last 64 KiB
    at = len(data) - 22 if data[-22:-18] == _EOCD else data.rfind(_EOCD, max(0, len(data) - 22 - 65535))
    if at < 0 or at + 22 > len(data):
        raise InputError(f"{name}: not a readable .npz archive (no zip end-of-directory record)")
    (cd_size,) = struct.unpack("<I", data[at + 12:at + 16])
    return cd_size


def _member_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, name: str) -> NpyMember:
    with zf.open(info) as fp:
        shape, fortran, dtype = _dc.npy_header(fp, f"{name}: member {info.filename}", InputError)
        offset = fp.tell()
    return NpyMember(info.filename[:-4], info, shape, fortran, dtype, offset)


def open_npz(data: bytes, name: str, allowed: tuple[str, ...], max_member_bytes: int) -> tuple[zipfile.ZipFile, dict[str, NpyMember]]:
    """Open an npz and read every member's ``.npy`` header; no array data is inflated yet."""
    if _central_directory_size(data, name) > MAX_NPZ_DIRECTORY_BYTES:
        raise InputError(f"{name}: npz directory is larger than {MAX_NPZ_DIRECTORY_BYTES} bytes (expected at most {len(allowed)} arrays)")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{name}: not a readable .npz archive ({exc})") from None
    names = [i.filename for i in zf.infolist()]
    keys = [n[:-4] for n in names if n.endswith(".npy")]
    if len(keys) != len(names) or len(set(keys)) != len(keys) or set(keys) - set(allowed):
        raise InputError(f"{name}: npz members {sorted(names)[:8]} are not allowed (allowed: {', '.join(k + '.npy' for k in allowed)}, once each)")
    members = {}
    for info in zf.infolist():
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise InputError(f"{name}: member {info.filename} uses zip compression method {info.compress_type} (expected stored or deflate)")
        if info.flag_bits & 0x1:
            raise InputError(f"{name}: member {info.filename} is encrypted")
        if info.file_size > max_member_bytes:
            raise InputError(f"{name}: member {info.filename} declares {info.file_size} uncompressed bytes, exceeds the limit of {max_member_bytes}")
        m = _member_header(zf, info, name)
        members[m.key] = m
    return zf, members


def read_member(zf: zipfile.ZipFile, m: NpyMember, name: str) -> np.ndarray:
    """Inflate one member whose header was checked; exactly ``m.nbytes`` of data, into a fresh array."""
    buf = bytearray(m.nbytes)
    view = memoryview(buf)
    try:
        with zf.open(m.info) as fp:
            fp.read(m.data_offset)  # the .npy header, already checked
            got = 0
            while got < m.nbytes:
                k = fp.readinto(view[got:])
                if not k:
                    break
                got += k
    except (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError) as exc:
        raise InputError(f"{name}: member {m.info.filename} is corrupt ({exc})") from None
    if got != m.nbytes:
        raise InputError(f"{name}: member {m.info.filename} holds {got} data bytes, its header declares {m.nbytes}")
    arr = np.frombuffer(buf, dtype=m.dtype)
    return arr.reshape(m.shape[::-1]).transpose() if m.fortran_order else arr.reshape(m.shape)
