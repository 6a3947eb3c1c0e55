"""The one header check before decode, for every image-like file clon reads: RGB images, depth maps,
BOP masks, onboarded templates, request bodies.

What a file *declares* is read without decompressing any of it: width, height, channels and bit depth
from the format's own header (PNG IHDR, JPEG SOFn, TIFF first IFD, BMP info header, WebP VP8/VP8L/VP8X);
shape and dtype from a ``.npy`` header. So a 1 MB PNG declaring 20000 x 20000 is refused before OpenCV
allocates gigabytes, and a depth map or mask is refused when it is not the size of its image. Formats
without a parser here are refused, not guessed.

Each reader raises its own error type (``error=``: the runtime's ``InputError``, the BOP reader's
``BopFormatError``...), so the check lives here, below every stage that reads files. Standard library at
import time (``runtime.config`` reads the pixel limit from here); numpy and OpenCV load in the readers.
"""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from clon.errors import ClonError

MAX_IMAGE_PIXELS = 50_000_000  # ~ 8k x 6k; far beyond any model input (SAM 3: 1008^2), refuse rather than thrash
MAX_CHANNELS = 4  # gray, gray+alpha, RGB, RGBA: all the runtime converts (see runtime.inputs)
MAX_BITS = 16  # per sample of a colour image; float depth TIFFs have 32
# file names of the formats parsed below: what every image reader (a folder of images, a BOP scene) looks for
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
NPY_NUMERIC_KINDS = "fiu"  # float, signed, unsigned: what a depth map can be (no bool, complex, str, object)


@dataclass(frozen=True)
class ImageHeader:
    fmt: str
    width: int
    height: int
    channels: int
    bits: int  # per sample

    @property
    def pixels(self) -> int:
        return self.width * self.height


def _need(data: bytes, n: int, fmt: str, name: str, error) -> None:
    if len(data) < n:
        raise error(f"{name}: {fmt} header truncated ({len(data)} bytes, need {n})")


def _png(data: bytes, name: str, error) -> ImageHeader:
    # PNG (W3C, 3rd ed.) 5.2 signature, 11.2.1 IHDR: the first chunk; colour types 0/2/3/4/6
    _need(data, 29, "PNG", name, error)
    length, ctype = struct.unpack(">I4s", data[8:16])
    if ctype != b"IHDR" or length != 13:
        raise error(f"{name}: PNG does not start with an IHDR chunk (got {ctype!r})")
    w, h, bits, colour = struct.unpack(">IIBB", data[16:26])
    channels = {0: 1, 2: 3, 3: 4, 4: 2, 6: 4}.get(colour)
    if channels is None:
        raise error(f"{name}: PNG colour type {colour} is invalid (expected 0, 2, 3, 4 or 6)")
    return ImageHeader("PNG", w, h, channels, bits)


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_JPEG_STANDALONE = {0x01, 0xD8, *range(0xD0, 0xD8)}


def _jpeg(data: bytes, name: str, error) -> ImageHeader:
    # ITU-T T.81 B.1.1: marker segments FF xx [len16 ...]; B.2.2 frame header SOFn: P, Y, X, Nf
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise error(f"{name}: JPEG marker expected at byte {i}, got 0x{data[i]:02x}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte (B.1.1.2)
            i += 1
            continue
        if marker in _JPEG_STANDALONE:
            i += 2
            continue
        (seglen,) = struct.unpack(">H", data[i + 2:i + 4])
        if marker in _JPEG_SOF:
            _need(data, i + 10, "JPEG", name, error)
            bits, h, w, nf = struct.unpack(">BHHB", data[i + 4:i + 10])
            if h == 0:
                raise error(f"{name}: JPEG height defined by a DNL marker is not supported")
            return ImageHeader("JPEG", w, h, nf, bits)
        if marker in (0xDA, 0xD9):  # scan / end before any frame header
            break
        i += 2 + seglen
    raise error(f"{name}: JPEG has no frame header (SOFn) before its scan data")


def _tiff(data: bytes, name: str, error) -> ImageHeader:
    # TIFF 6.0 section 2: 8-byte header, IFD = count16 + 12-byte entries (tag, type, count, value)
    end = "<" if data[:2] == b"II" else ">"
    _need(data, 8, "TIFF", name, error)
    (off,) = struct.unpack(end + "I", data[4:8])
    _need(data, off + 2, "TIFF", name, error)
    (n,) = struct.unpack(end + "H", data[off:off + 2])
    _need(data, off + 2 + 12 * n, "TIFF", name, error)
    tags = {}
    for k in range(n):
        tag, typ, count, raw = struct.unpack(end + "HHI4s", data[off + 2 + 12 * k:off + 14 + 12 * k])
        if typ == 3:  # SHORT: first value inline when it fits, else at the offset
            if count <= 2:
                val = struct.unpack(end + "H", raw[:2])[0]
            else:
                (at,) = struct.unpack(end + "I", raw)
                _need(data, at + 2, "TIFF", name, error)
                val = struct.unpack(end + "H", data[at:at + 2])[0]
        elif typ == 4:  # LONG
            val = struct.unpack(end + "I", raw)[0]
        else:
            continue
        tags.setdefault(tag, val)
    if 256 not in tags or 257 not in tags:
        raise error(f"{name}: TIFF first directory has no ImageWidth/ImageLength tags")
    return ImageHeader("TIFF", tags[256], tags[257], tags.get(277, 1), tags.get(258, 1))


def _bmp(data: bytes, name: str, error) -> ImageHeader:
    # Microsoft BITMAPFILEHEADER (14 bytes) + BITMAPCOREHEADER (12) or BITMAPINFOHEADER (>= 40)
    _need(data, 26, "BMP", name, error)
    (size,) = struct.unpack("<I", data[14:18])
    if size == 12:
        w, h, _, bpp = struct.unpack("<HHHH", data[18:26])
    else:
        _need(data, 30, "BMP", name, error)
        w, h, _, bpp = struct.unpack("<iiHH", data[18:30])
    return ImageHeader("BMP", abs(w), abs(h), 4 if bpp == 32 else 3, 8)


def _webp(data: bytes, name: str, error) -> ImageHeader:
    # RFC 9649: RIFF container; 'VP8 ' (RFC 6386 9.1), 'VP8L' (3.2.1), 'VP8X' canvas size (2.7)
    _need(data, 30, "WebP", name, error)
    chunk = data[12:16]
    if chunk == b"VP8 ":
        if data[23:26] != b"\x9d\x01\x2a":
            raise error(f"{name}: WebP VP8 frame has no start code")
        w, h = struct.unpack("<HH", data[26:30])
        return ImageHeader("WebP", w & 0x3FFF, h & 0x3FFF, 3, 8)
    if chunk == b"VP8L":
        (bits,) = struct.unpack("<I", data[21:25])
        return ImageHeader("WebP", (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1, 4, 8)
    if chunk == b"VP8X":
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
        return ImageHeader("WebP", w, h, 4, 8)
    raise error(f"{name}: WebP chunk {chunk!r} is not VP8, VP8L or VP8X")


def image_header(data: bytes, name: str, error=ClonError) -> ImageHeader:
    """What the encoded image declares; ``error`` for formats this module cannot pre-check."""
    head = bytes(data[:16])
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return _png(data, name, error)
    if head.startswith(b"\xff\xd8\xff"):
        return _jpeg(data, name, error)
    if head.startswith((b"II*\x00", b"MM\x00*")):
        return _tiff(data, name, error)
    if head.startswith(b"BM"):
        return _bmp(data, name, error)
    if head.startswith(b"RIFF") and head[8:12] == b"WEBP":
        return _webp(data, name, error)
    raise error(f"{name}: not a readable image (unrecognised format: expected a PNG, JPEG, TIFF, BMP or WebP signature, "
                f"got {head[:8]!r})")


def check_image_header(hdr: ImageHeader, name: str, max_pixels: int = MAX_IMAGE_PIXELS, error=ClonError,
                       channels: tuple[int, int] = (1, MAX_CHANNELS), max_bits: int = MAX_BITS,
                       hw: tuple[int, int] | None = None, what: str = "image") -> ImageHeader:
    """Refuse, before decoding, what its reader could not use or what would decode to too much memory.

    ``channels``: the inclusive range the reader accepts; ``hw``: the (height, width) it must have (a depth
    map or mask of an image).
    """
    if hdr.width == 0 or hdr.height == 0:
        raise error(f"{name}: {hdr.fmt} header declares an empty image ({hdr.width}x{hdr.height})")
    lo, hi = channels
    if not lo <= hdr.channels <= hi:
        want = f"{lo}" if lo == hi else f"{lo} to {hi}"
        raise error(f"{name}: {hdr.fmt} header declares {hdr.channels} channels (expected {want} for a {what})")
    if not 1 <= hdr.bits <= max_bits:
        raise error(f"{name}: {hdr.fmt} header declares {hdr.bits}-bit samples "
                    f"(expected {'8- or 16-bit' if max_bits <= 16 else f'at most {max_bits}-bit'})")
    if hdr.pixels > max_pixels:
        raise error(
            f"{name}: {hdr.fmt} header declares {hdr.width}x{hdr.height} = {hdr.pixels / 1e6:.1f} MP, exceeds the limit "
            f"of {max_pixels / 1e6:.0f} MP (refused before decoding)")
    if hw is not None and (hdr.height, hdr.width) != tuple(hw):
        raise error(f"{name}: {what} is {hdr.width}x{hdr.height} px but the image is {hw[1]}x{hw[0]} px "
                    "(refused before decoding; register/resize it to the colour image)")
    return hdr


def max_encoded_bytes(max_pixels: int = MAX_IMAGE_PIXELS) -> int:
    """Largest image file worth reading: an uncompressed 16-bit RGBA image at the pixel limit, plus 16 MiB of metadata."""
    return int(max_pixels) * 8 + (1 << 24)


def read_encoded(path: str | os.PathLike, error=ClonError, max_pixels: int = MAX_IMAGE_PIXELS, what: str = "image") -> bytes:
    """The bytes of an image file, refused when missing, empty or larger than any image within the limit."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} file not found")
    size = path.stat().st_size
    if size == 0:
        raise error(f"{path}: {what} file is empty (0 bytes)")
    if size > max_encoded_bytes(max_pixels):
        raise error(f"{path}: {what} file of {size} bytes is larger than any image within the "
                    f"{max_pixels / 1e6:.0f} MP limit can be ({max_encoded_bytes(max_pixels)} bytes)")
    return path.read_bytes()


def decode_checked(data: bytes, name: str, flags: int, error=ClonError, max_pixels: int = MAX_IMAGE_PIXELS, **check):
    """Header check (``check_image_header`` with ``check``), then ``cv2.imdecode``; the decoded array.

    The decoded size must match the declared one (as pixels: OpenCV may apply an EXIF rotation).
    """
    import cv2
    import numpy as np

    if not len(data):
        raise error(f"{name}: empty image (0 bytes)")
    hdr = check_image_header(image_header(data, name, error), name, max_pixels, error, **check)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise error(f"{name}: not a readable {check.get('what', 'image')} (corrupt or unsupported format)")
    if img.shape[0] * img.shape[1] != hdr.pixels:
        raise error(f"{name}: decodes to {img.shape[1]}x{img.shape[0]} px but its {hdr.fmt} header declares "
                    f"{hdr.width}x{hdr.height}")
    return img


def read_image_file(path: str | os.PathLike, flags: int, error=ClonError, max_pixels: int = MAX_IMAGE_PIXELS, **check):
    """``read_encoded`` + ``decode_checked``: every image-like file clon reads goes through here."""
    data = read_encoded(path, error, max_pixels, check.get("what", "image"))
    return decode_checked(data, str(path), flags, error, max_pixels, **check)


def image_file_size(path: str | os.PathLike, error=ClonError, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """(height, width) an image file declares, from its header alone (nothing decoded)."""
    hdr = image_header(read_encoded(path, error, max_pixels), str(path), error)
    return int(hdr.height), int(hdr.width)


# ----------------------------------------------------------------------------------------------------
# .npy (NEP 1: magic, version, little-endian header length, a Python-literal dict header, the data)
# ----------------------------------------------------------------------------------------------------


def npy_header(fp, name: str, error=ClonError):
    """(shape, fortran_order, dtype) from an open ``.npy`` stream, positioned at the data afterwards."""
    import zipfile
    import zlib

    import numpy as np

    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise ValueError(f".npy format version {version} (expected 1.0 or 2.0)")
    except (ValueError, SyntaxError, TypeError, zipfile.BadZipFile, zlib.error, EOFError, OverflowError) as exc:
        raise error(f"{name}: no valid .npy header ({exc})") from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise error(f"{name}: .npy dtype {dtype}; object, structured and pickled arrays are refused")
    if any(s < 0 for s in shape):
        raise error(f"{name}: .npy header declares a negative shape {shape}")
    return tuple(int(s) for s in shape), bool(fortran), dtype


def read_npy(path: str | os.PathLike, error=ClonError, kinds: str = NPY_NUMERIC_KINDS, max_pixels: int = MAX_IMAGE_PIXELS,
             hw: tuple[int, int] | None = None, what: str = "depth map"):
    """A 2-D (or [H,W,1]) numeric ``.npy`` map, its header checked before any data is read.

    Refused from the header: dtypes outside ``kinds`` (strings, complex, bool, objects), other ranks,
    more than ``max_pixels`` elements, a size other than ``hw``; then exactly the declared bytes are read.
    """
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} file not found")
    with open(path, "rb") as fp:
        shape, fortran, dtype = npy_header(fp, str(path), error)
        if dtype.kind not in kinds or dtype.itemsize > 8:
            raise error(f"{path}: .npy {what} has dtype {dtype} (expected a real float or integer map)")
        if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] != 1):
            raise error(f"{path}: .npy {what} has shape {shape} (expected a single-channel map [H,W])")
        if shape[0] * shape[1] > max_pixels:
            raise error(f"{path}: .npy {what} declares {shape[1]}x{shape[0]} = {shape[0] * shape[1] / 1e6:.1f} MP, "
                        f"exceeds the limit of {max_pixels / 1e6:.0f} MP (refused before reading)")
        if hw is not None and tuple(shape[:2]) != tuple(hw):
            raise error(f"{path}: {what} is {shape[1]}x{shape[0]} px but the image is {hw[1]}x{hw[0]} px "
                        "(refused before reading; register/resize it to the colour image)")
        count = math.prod(shape)
        data = fp.read(count * dtype.itemsize)
    if len(data) != count * dtype.itemsize:
        raise error(f"{path}: .npy holds {len(data)} data bytes, its header declares {count * dtype.itemsize}")
    arr = np.frombuffer(data, dtype=dtype)
    return arr.reshape(shape[::-1]).transpose() if fortran else arr.reshape(shape)
