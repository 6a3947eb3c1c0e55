"""Bit-packed proposal masks: exact round trip, selection, and the size the detector relies on."""

import numpy as np
import pytest

from clon.runtime.masks import PackedMasks, row_bytes
from clon.runtime.proposals import Proposals


@pytest.mark.parametrize("width", [1, 7, 8, 63, 64, 65, 640])
def test_pack_unpack_round_trip(width):
    rng = np.random.default_rng(width)
    masks = rng.random((5, 9, width)) < 0.3
    packed = PackedMasks.pack(masks)
    assert packed.shape == (5, 9, width) and len(packed) == 5
    assert packed.bits.shape == (5, 9, row_bytes(width)) and row_bytes(width) % 8 == 0
    np.testing.assert_array_equal(packed.unpack(), masks)
    # bit b of word q is pixel 64 q + b (what the NMS kernel reads)
    words = packed.words()
    y, x = (int(v) for v in np.argwhere(masks[2])[-1])
    assert (int(words[2, y, x // 64]) >> (x % 64)) & 1 == 1


def test_one_bit_per_pixel():
    masks = np.ones((100, 480, 640), bool)
    assert PackedMasks.pack(masks).bits.nbytes * 8 == masks.nbytes


def test_select_set_and_concatenate():
    rng = np.random.default_rng(0)
    masks = rng.random((6, 4, 70)) < 0.5
    packed = PackedMasks.pack(masks)
    np.testing.assert_array_equal(packed[np.array([4, 1])].unpack(), masks[[4, 1]])
    np.testing.assert_array_equal(packed[masks.any(axis=(1, 2)) & (np.arange(6) % 2 == 0)].unpack(), masks[::2])
    np.testing.assert_array_equal(packed[3].unpack(), masks[3:4])
    slot = PackedMasks.empty(2, 4, 70)
    slot.set(1, masks[5])
    np.testing.assert_array_equal(slot.unpack()[1], masks[5])
    assert not slot.unpack()[0].any()
    both = PackedMasks.concatenate([packed, slot])
    assert both.shape == (8, 4, 70)
    with pytest.raises(ValueError, match="widths"):
        PackedMasks.concatenate([packed, PackedMasks.empty(1, 4, 71)])


def test_refuses_a_layout_the_kernels_cannot_read():
    with pytest.raises(ValueError, match=r"uint8 \[N,H,16\] for width 100"):
        PackedMasks(np.zeros((2, 3, 13), np.uint8), 100)
    with pytest.raises(ValueError, match=r"masks must be \[N,H,W\]"):
        PackedMasks.pack(np.zeros((4, 4), bool))


def test_proposals_store_bool_masks_packed():
    masks = np.zeros((2, 5, 9), bool)
    masks[1, 2, 3] = True
    props = Proposals(masks, np.zeros((2, 4), np.float32), np.array([0.2, 0.9], np.float32), np.zeros(2, np.int32))
    assert isinstance(props.masks, PackedMasks)
    np.testing.assert_array_equal(props.select(np.array([1])).masks.unpack(), masks[1:])
