"""The status-packet framing the SDK lacks, on bytes alone (the pty round trips are in test_bus.py)."""

from clon.robot.feetech.port import broadcast_ping_packet, parse_pings
from clon.robot.sim.bus import status_packet


def test_broadcast_ping_is_protocol_0_ping_to_id_0xfe():
    assert broadcast_ping_packet() == bytes([0xFF, 0xFF, 0xFE, 0x02, 0x01, 0xFE])


def test_parse_pings_keeps_whole_replies_and_skips_noise_and_corrupt_ones():
    corrupt = bytearray(status_packet(3, 0))
    corrupt[-1] ^= 0xFF
    data = b"\x00\xff" + status_packet(1, 0) + bytes(corrupt) + status_packet(6, 0x20) + status_packet(2, 0, b"\x09")
    assert parse_pings(data) == {1: 0, 6: 0x20}  # id 2's reply carries a param: not a ping answer
