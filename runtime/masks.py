"""Bit-packed proposal masks: one bit per pixel from the mask head to NMS, bool only for the survivors.

SAM 3 keeps every query above the score threshold (there is no top-K), so an image can carry
thousands of full-resolution proposal masks before NMS: 6,800 bool masks at 640x480 are 2.1 GB, and
every selection copied them again. Packed, the same stack is 260 MB, and the NMS kernel reads it 64
pixels per word (runtime/nms.py).

Layout: ``bits`` is uint8 [N,H,B] from ``np.packbits(..., axis=-1, bitorder="little")``, each row
zero-padded to B = 8 * ceil(W / 64) bytes, so it can be viewed as little-endian uint64 words in which
bit b of word q is pixel x = 64 q + b.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def row_bytes(width: int) -> int:
    """Bytes per packed row: whole uint64 words."""
    return 8 * (-(-int(width) // 64))


@dataclass(frozen=True)
class PackedMasks:
    """A stack of N binary masks of H x ``width`` pixels, 1 bit per pixel."""

    bits: np.ndarray  # uint8 [N,H,row_bytes(width)]
    width: int

    def __post_init__(self) -> None:
        b = self.bits
        if b.dtype != np.uint8 or b.ndim != 3 or b.shape[2] != row_bytes(self.width) or not b.flags.c_contiguous:
            raise ValueError(f"packed masks: expected C-contiguous uint8 [N,H,{row_bytes(self.width)}] "
                             f"for width {self.width}, got {b.dtype} {b.shape}")

    @classmethod
    def empty(cls, n: int, height: int, width: int) -> "PackedMasks":
        return cls(np.zeros((int(n), int(height), row_bytes(width)), np.uint8), int(width))

    @classmethod
    def pack(cls, masks) -> "PackedMasks":
        """bool (or 0/1) [N,H,W] -> packed."""
        if isinstance(masks, PackedMasks):
            return masks
        masks = np.asarray(masks)
        if masks.ndim != 3:
            raise ValueError(f"masks must be [N,H,W], got shape {masks.shape}")
        out = cls.empty(*masks.shape)
        if masks.size:
            out.bits[:, :, : -(-masks.shape[2] // 8)] = np.packbits(masks.astype(bool, copy=False), axis=-1, bitorder="little")
        return out

    @classmethod
    def concatenate(cls, stacks: list["PackedMasks"]) -> "PackedMasks":
        widths = {s.width for s in stacks}
        if len(widths) != 1:
            raise ValueError(f"packed masks: cannot concatenate widths {sorted(widths)}")
        return cls(np.concatenate([s.bits for s in stacks]), widths.pop())

    def set(self, i: int, mask: np.ndarray) -> None:
        """Pack one bool [H,W] mask into slot ``i`` (no full-stack bool temporary)."""
        self.bits[i, :, : -(-self.width // 8)] = np.packbits(mask, axis=-1, bitorder="little")

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.bits.shape[0], self.bits.shape[1], self.width)

    def __len__(self) -> int:
        return int(self.bits.shape[0])

    def __getitem__(self, index) -> "PackedMasks":
        """Rows ``index`` (an index array, bool mask or slice), as a new stack."""
        sel = self.bits[index]
        return PackedMasks(np.ascontiguousarray(sel if sel.ndim == 3 else sel[None]), self.width)

    def words(self) -> np.ndarray:
        """The same memory as uint64 [N,H,row_bytes/8] (little-endian: bit b of word q = pixel 64 q + b)."""
        return self.bits.view("<u8")

    def unpack(self) -> np.ndarray:
        """bool [N,H,W]."""
        return np.unpackbits(self.bits, axis=-1, count=self.width, bitorder="little").view(bool)
