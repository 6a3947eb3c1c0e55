"""The wire side of the Feetech bus: ``scservo_sdk``'s port and packet handler, hardened, and the status-packet
framing the SDK lacks (broadcast ping, the replies to one SYNC_READ).

A failing serial port (adapter unplugged: pyserial's ``SerialException``, ``OSError``, ``termios.error``)
becomes ``PortLostError`` here, at the one place every byte passes, so the bus above can turn torque off.
Feetech protocol 0 status packet: FF FF ID LEN ERR PARAM.. CHK, CHK = ~(ID+LEN+ERR+PARAMS).
"""

from __future__ import annotations

import contextlib
import termios
import time

import scservo_sdk as scs
import serial

from clon.robot.feetech.control_table import PROTOCOL_VERSION
from clon.robot.feetech.errors import PortLostError, describe_fault

# What pyserial/termios raise when the port goes away mid-use: read/write give SerialException (an
# OSError) "[Errno 5] Input/output error", flush/tcdrain give termios.error, a closed handle ValueError.
_SERIAL_FAULTS = (OSError, termios.error, serial.SerialException, ValueError)


class Port(scs.PortHandler):
    """PortHandler that locks the port exclusively and can wait longer than the SDK's 34 ms."""

    WRITE_TIMEOUT_S = 1.0  # an adapter that stops draining must not hang the driver with torque on

    def __init__(self, port_name: str, min_timeout_ms: float = 0.0) -> None:
        super().__init__(port_name)
        self.min_timeout_ms = float(min_timeout_ms)
        self.lost = False

    def setupPort(self, cflag_baud):  # noqa: N802 (SDK name)
        if self.is_open:
            self.closePort()
        self.ser = serial.Serial(
            port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS, timeout=0, exclusive=True,
            write_timeout=self.WRITE_TIMEOUT_S,
        )
        self.is_open = True
        self.lost = False
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True

    def closePort(self):  # noqa: N802
        with contextlib.suppress(Exception):
            if self.ser is not None:
                self.ser.close()
        self.is_open = False

    def _io(self, op: str, *args):
        """Every byte to/from the port goes through here: a serial fault becomes ``PortLostError``."""
        if self.ser is None or not self.is_open:
            self.is_using = False
            raise PortLostError(f"serial port {self.port_name!r} is not open ({op})")
        try:
            attr = getattr(self.ser, op)
            return attr(*args) if callable(attr) else attr
        except _SERIAL_FAULTS as exc:
            self.is_using = False  # the SDK would otherwise answer COMM_PORT_BUSY forever after
            self.lost = True
            raise PortLostError(f"serial port {self.port_name!r} failed ({op}): {describe_fault(exc)}") from None

    def readPort(self, length):  # noqa: N802
        return self._io("read", length)

    def writePort(self, packet):  # noqa: N802
        return self._io("write", bytes(packet))

    def getBytesAvailable(self):  # noqa: N802
        return self._io("in_waiting")

    def clearPort(self):  # noqa: N802
        # The SDK only flushes output; leftover replies (after a timeout or a corrupt packet) would be read
        # as the answer to the next instruction, so drop pending input before every transmission too.
        self._io("flush")
        self._io("reset_input_buffer")

    def setPacketTimeout(self, packet_length):  # noqa: N802
        super().setPacketTimeout(packet_length)
        self.packet_timeout = max(self.packet_timeout, self.min_timeout_ms)


class PacketHandler(scs.protocol_packet_handler):
    """The SDK's packet handler, remembering the last status packet: the SDK slices a read's data without
    checking the packet's LENGTH, so a reply with too few params would hand its checksum over as data."""

    def __init__(self) -> None:
        scs.SCS_SETEND(PROTOCOL_VERSION)  # what scs.PacketHandler(PROTOCOL_VERSION) does before constructing
        super().__init__()
        self.last_rx: list[int] | None = None

    def rxPacket(self, port):  # noqa: N802 (SDK name)
        packet, result = super().rxPacket(port)
        self.last_rx = packet
        return packet, result


def broadcast_ping_packet() -> bytes:
    """PING to id 0xFE: every motor answers with a status packet (protocol 0 carries no model number)."""
    pkt = [0xFF, 0xFF, scs.BROADCAST_ID, 2, scs.INST_PING, 0]
    pkt[-1] = (~sum(pkt[2:-1])) & 0xFF
    return bytes(pkt)


def collect(port: Port, pkt: bytes, wait_s: float) -> bytearray:
    """Send ``pkt`` and gather every byte that arrives within ``wait_s`` (replies from an unknown set of ids)."""
    port.clearPort()
    port.writePort(pkt)
    deadline = time.monotonic() + wait_s
    data = bytearray()
    while time.monotonic() < deadline:
        data += port.readPort(256)
        time.sleep(0.002)
    return data


def parse_pings(data: bytes) -> dict[int, int]:
    """The parameterless status packets in ``data`` whose checksum holds: {id: error byte}."""
    found: dict[int, int] = {}
    i = 0
    while i + 6 <= len(data):
        if data[i] == 0xFF and data[i + 1] == 0xFF and data[i + 3] == 2:
            body = data[i + 2 : i + 5]
            if (~sum(body)) & 0xFF == data[i + 5]:
                found[data[i + 2]] = data[i + 4]
                i += 6
                continue
        i += 1
    return found


def collect_status(port: Port, ids: set[int]) -> tuple[dict[int, tuple[int, list[int]]], set[int]]:
    """Status packets after a SYNC_READ until every id answered or the packet timeout: {id: (error, params)}
    and the ids whose packet arrived corrupt. Parsed here rather than with the SDK's ``readRx``, which skips
    the packets of other ids while looking for one that was lost, so one lost packet would cost the whole
    group."""
    got: dict[int, tuple[int, list[int]]] = {}
    garbled: set[int] = set()
    buf: list[int] = []
    while len(got) < len(ids):
        chunk = port.readPort(256)
        if not chunk:
            time.sleep(0.0002)  # the SDK spins here; leave the CPU to the motors' side of the link
        buf.extend(chunk)
        while True:
            start = next((i for i in range(len(buf) - 1) if buf[i] == 0xFF and buf[i + 1] == 0xFF), -1)
            if start < 0:
                del buf[: max(len(buf) - 1, 0)]
                break
            del buf[:start]
            if len(buf) < 4:
                break
            total = buf[3] + 4
            if buf[3] < 2 or buf[2] > 0xFD:  # not a status packet header: resynchronise
                del buf[:1]
                continue
            if len(buf) < total:
                break
            pkt, rest = buf[:total], buf[total:]
            if (~sum(pkt[2:-1])) & 0xFF != pkt[-1]:
                garbled.add(pkt[2])
                del buf[:2]
                continue
            if pkt[2] in ids:
                got[pkt[2]] = (pkt[4], pkt[5:-1])
                garbled.discard(pkt[2])
            buf = rest
        if len(got) < len(ids) and port.isPacketTimeout():
            break
    port.is_using = False
    return got, garbled


__all__ = ["Port", "PacketHandler", "broadcast_ping_packet", "collect", "parse_pings", "collect_status"]
