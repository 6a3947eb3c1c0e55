"""The SO-101's Feetech bus on ``scservo_sdk``: ping/scan, read/write, sync read/write, torque, config.

Every communication failure becomes a named ``BusError`` that says which port/motor/register failed
and what was expected, so a loose cable reads as "motor 'elbow_flex' (id 3) did not answer", never
as a numpy error or a silently zero position.
"""

from __future__ import annotations

import contextlib
import errno
import time
from collections.abc import Iterable

import serial
import scservo_sdk as scs

from clon.errors import ClonError
from clon.robot.control_table import (
    BAUDRATES,
    CONTROL_TABLE,
    DEFAULT_BAUDRATE,
    ERRBIT_ANGLE,
    ERRBIT_OVERCURRENT,
    ERRBIT_OVERHEAT,
    ERRBIT_OVERLOAD,
    ERRBIT_VOLTAGE,
    LEROBOT_BUS_CONFIG,
    LEROBOT_GRIPPER_CONFIG,
    MODEL_STS3215,
    PROTOCOL_VERSION,
    SO101_MOTORS,
    Motor,
    decode_register,
    encode_register,
)


class BusError(ClonError):
    """Base of every servo-bus failure."""


class PortNotFoundError(BusError):
    pass


class PortBusyError(BusError):
    pass


class BaudrateError(BusError):
    """No motor answers at the configured baud rate."""


class MotorNotRespondingError(BusError):
    pass


class ChecksumError(BusError):
    """A status packet arrived corrupt (noise, wrong baud rate, a failing motor)."""


class MotorHardwareError(BusError):
    """A motor reported an error bit (voltage, angle, overheat, over-current, overload)."""


class MotorOverloadError(MotorHardwareError):
    pass


class MotorMismatchError(BusError):
    """The motors found are not the arm that was expected (missing ids, another model)."""


_ERROR_BITS = (
    (ERRBIT_OVERLOAD, "overload"),
    (ERRBIT_OVERHEAT, "overheat"),
    (ERRBIT_OVERCURRENT, "over-current"),
    (ERRBIT_VOLTAGE, "input voltage"),
    (ERRBIT_ANGLE, "angle sensor"),
)


class _Port(scs.PortHandler):
    """PortHandler that locks the port exclusively and can wait longer than the SDK's 34 ms."""

    def __init__(self, port_name: str, min_timeout_ms: float = 0.0) -> None:
        super().__init__(port_name)
        self.min_timeout_ms = float(min_timeout_ms)

    def setupPort(self, cflag_baud):  # noqa: N802 (SDK name)
        if self.is_open:
            self.closePort()
        self.ser = serial.Serial(
            port=self.port_name, baudrate=self.baudrate, bytesize=serial.EIGHTBITS, timeout=0, exclusive=True
        )
        self.is_open = True
        self.ser.reset_input_buffer()
        self.tx_time_per_byte = (1000.0 / self.baudrate) * 10.0
        return True

    def clearPort(self):  # noqa: N802
        # The SDK only flushes output; leftover replies (after a timeout or a corrupt packet) would be read
        # as the answer to the next instruction, so drop pending input before every transmission too.
        self.ser.flush()
        self.ser.reset_input_buffer()

    def setPacketTimeout(self, packet_length):  # noqa: N802
        super().setPacketTimeout(packet_length)
        self.packet_timeout = max(self.packet_timeout, self.min_timeout_ms)


class FeetechBus:
    """A bus of STS3215 motors addressed by name. Values are raw register values (ticks for positions)."""

    def __init__(
        self,
        port: str,
        motors: Iterable[Motor] = SO101_MOTORS,
        baudrate: int = DEFAULT_BAUDRATE,
        min_timeout_ms: float = 0.0,
        retries: int = 1,
    ) -> None:
        self.port_name = port
        self.motors: dict[str, Motor] = {m.name: m for m in motors}
        self.baudrate = int(baudrate)
        self.retries = int(retries)
        self._port = _Port(port, min_timeout_ms)
        self._ph = scs.PacketHandler(PROTOCOL_VERSION)
        self.connected = False

    # ---- connection ------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the serial port only (no motor checks): ``scan`` uses this."""
        if self.baudrate not in BAUDRATES:
            raise BaudrateError(f"baud rate {self.baudrate} is not one the STS3215 supports: {list(BAUDRATES)}")
        self._port.baudrate = self.baudrate
        try:
            self._port.openPort()
        except serial.SerialException as exc:
            code = getattr(exc, "errno", None)
            text = str(exc)
            if code == errno.ENOENT or "No such file" in text:
                raise PortNotFoundError(
                    f"serial port {self.port_name!r} does not exist; is the arm's USB adapter plugged in? "
                    "(on Linux it is usually /dev/ttyACM0 or /dev/ttyUSB0; `clon robot sim-bus` gives a simulated one)"
                ) from None
            if code in (errno.EBUSY, errno.EAGAIN, errno.EACCES) or "lock" in text.lower() or "busy" in text.lower():
                what = "is in use by another program" if code != errno.EACCES else "is not accessible (permissions)"
                raise PortBusyError(f"serial port {self.port_name!r} {what}: {text}") from None
            raise BusError(f"cannot open serial port {self.port_name!r}: {text}") from None

    def connect(self, check: bool = True) -> None:
        """Open the port and check that every expected motor answers with the expected model."""
        self.open()
        self.connected = True
        if not check:
            return
        found: dict[str, int | None] = {}
        for name, m in self.motors.items():
            found[name] = self.ping(name)
        missing = [n for n, model in found.items() if model is None]
        if len(missing) == len(self.motors):
            other = self._probe_other_baudrates()
            self.disconnect(disable_torque=False)
            hint = f" Motors answered at {other} baud: use --baudrate {other}." if other else (
                " Check the power supply and the cable, and that the port is the arm's."
            )
            raise BaudrateError(
                f"no motor answered on {self.port_name!r} at {self.baudrate} baud (expected ids "
                f"{[m.id for m in self.motors.values()]}).{hint}"
            )
        if missing:
            self.disconnect(disable_torque=False)
            desc = ", ".join(f"{n!r} (id {self.motors[n].id})" for n in missing)
            raise MotorNotRespondingError(f"motor(s) {desc} did not answer a ping on {self.port_name!r}")
        wrong = {n: model for n, model in found.items() if model != self.motors[n].model}
        if wrong:
            self.disconnect(disable_torque=False)
            desc = ", ".join(f"{n!r}: model {model}, expected {self.motors[n].model}" for n, model in wrong.items())
            raise MotorMismatchError(f"unexpected motor model on {self.port_name!r}: {desc}")

    def _probe_other_baudrates(self) -> int | None:
        for baud in BAUDRATES:
            if baud == self.baudrate:
                continue
            try:
                self._port.setBaudRate(baud)
                if self.broadcast_ping():
                    return baud
            except (serial.SerialException, OSError, BusError):
                continue
            finally:
                with contextlib.suppress(Exception):
                    self._port.setBaudRate(self.baudrate)
        return None

    def disconnect(self, disable_torque: bool = True) -> None:
        """Close the port; torque is turned off first (LeRobot's default) so the arm is never left driven."""
        if not self._port.is_open:
            self.connected = False
            return
        try:
            if disable_torque:
                self.torque_off_all()
        finally:
            self._port.closePort()
            self.connected = False

    def __enter__(self) -> "FeetechBus":
        if not self.connected:
            self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    # ---- low level -------------------------------------------------------------------------------
    def _motor(self, motor: str | int) -> Motor:
        if isinstance(motor, int):
            for m in self.motors.values():
                if m.id == motor:
                    return m
            return Motor(motor, f"id{motor}")
        if motor not in self.motors:
            raise BusError(f"unknown motor {motor!r}; this bus has {list(self.motors)}")
        return self.motors[motor]

    def _check(self, m: Motor, what: str, result: int, error: int) -> None:
        if result == scs.COMM_RX_TIMEOUT:
            raise MotorNotRespondingError(f"motor {m.name!r} (id {m.id}) did not answer ({what}) on {self.port_name!r}")
        if result == scs.COMM_RX_CORRUPT:
            raise ChecksumError(
                f"motor {m.name!r} (id {m.id}) sent a corrupt status packet ({what}): bad checksum or length "
                f"(noise on the bus, a failing motor, or the wrong baud rate; configured {self.baudrate})"
            )
        if result != scs.COMM_SUCCESS:
            raise BusError(f"motor {m.name!r} (id {m.id}): {what} failed: {self._ph.getTxRxResult(result)}")
        self._check_error_byte(m, what, error)

    @staticmethod
    def _check_error_byte(m: Motor, what: str, error: int) -> None:
        if not error:
            return
        bits = [label for bit, label in _ERROR_BITS if error & bit]
        cls = MotorOverloadError if error & ERRBIT_OVERLOAD else MotorHardwareError
        raise cls(f"motor {m.name!r} (id {m.id}) reports {', '.join(bits) or hex(error)} error ({what})")

    def _retry(self, fn):
        last: BusError | None = None
        for _ in range(self.retries + 1):
            try:
                return fn()
            except (MotorNotRespondingError, ChecksumError) as exc:
                last = exc
                time.sleep(0.002)
        assert last is not None
        raise last

    def ping(self, motor: str | int) -> int | None:
        """Model number of the motor, or None if nothing answers."""
        m = self._motor(motor)

        def once():
            model, result, error = self._ph.ping(self._port, m.id)
            if result == scs.COMM_RX_TIMEOUT:
                raise MotorNotRespondingError(f"motor id {m.id} did not answer a ping")
            self._check(m, "ping", result, error)
            return model

        try:
            return self._retry(once)
        except MotorNotRespondingError:
            return None

    def broadcast_ping(self, wait_s: float = 0.05) -> dict[int, int]:
        """Ping id 0xFE and collect every status packet: {id: error byte}. No model numbers (protocol 0)."""
        pkt = [0xFF, 0xFF, scs.BROADCAST_ID, 2, scs.INST_PING, 0]
        pkt[-1] = (~sum(pkt[2:-1])) & 0xFF
        self._port.ser.reset_input_buffer()
        self._port.ser.write(bytes(pkt))
        deadline = time.monotonic() + wait_s
        data = bytearray()
        while time.monotonic() < deadline:
            data += self._port.ser.read(256)
            time.sleep(0.002)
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

    def scan(self) -> dict[int, int]:
        """All motors on the bus: {id: model number}."""
        ids = self.broadcast_ping()
        out: dict[int, int] = {}
        for mid in sorted(ids):
            model = self.ping(mid)
            if model is not None:
                out[mid] = model
        return out

    def read(self, register: str, motor: str | int, check_error_bits: bool = True) -> int:
        addr, size = CONTROL_TABLE[register]
        m = self._motor(motor)

        def once():
            data, result, error = self._ph.readTxRx(self._port, m.id, addr, size)
            self._check(m, f"read {register}", result, error if check_error_bits else 0)
            return decode_register(register, int.from_bytes(bytes(data[:size]), "little"))

        return self._retry(once)

    def write(self, register: str, motor: str | int, value: int) -> None:
        addr, size = CONTROL_TABLE[register]
        m = self._motor(motor)
        raw = list(encode_register(register, value).to_bytes(size, "little"))

        def once():
            result, error = self._ph.writeTxRx(self._port, m.id, addr, size, raw)
            self._check(m, f"write {register}={value}", result, error)

        self._retry(once)

    def sync_read(self, register: str, motors: Iterable[str] | None = None) -> dict[str, int]:
        """One SYNC_READ for all named motors; checks each status packet's error byte."""
        addr, size = CONTROL_TABLE[register]
        ms = [self._motor(n) for n in (motors if motors is not None else self.motors)]

        def once():
            ids = [m.id for m in ms]
            result = self._ph.syncReadTx(self._port, addr, size, ids, len(ids))
            if result != scs.COMM_SUCCESS:
                raise BusError(f"sync read {register} failed to send: {self._ph.getTxRxResult(result)}")
            out = {}
            for m in ms:
                data, result, error = self._ph.readRx(self._port, m.id, size)
                self._check(m, f"sync read {register}", result, error)
                out[m.name] = decode_register(register, int.from_bytes(bytes(data[:size]), "little"))
            return out

        return self._retry(once)

    def sync_write(self, register: str, values: dict[str, int]) -> None:
        """One SYNC_WRITE (broadcast, no status packets)."""
        addr, size = CONTROL_TABLE[register]
        group = scs.GroupSyncWrite(self._port, self._ph, addr, size)
        for name, value in values.items():
            m = self._motor(name)
            group.addParam(m.id, list(encode_register(register, int(value)).to_bytes(size, "little")))
        result = group.txPacket()
        if result != scs.COMM_SUCCESS:
            raise BusError(f"sync write {register} failed: {self._ph.getTxRxResult(result)}")

    # ---- torque and configuration ----------------------------------------------------------------
    def enable_torque(self, motors: Iterable[str] | None = None) -> None:
        for name in motors if motors is not None else self.motors:
            self.write("Torque_Enable", name, 1)
            self.write("Lock", name, 1)

    def disable_torque(self, motors: Iterable[str] | None = None) -> None:
        for name in motors if motors is not None else self.motors:
            self.write("Torque_Enable", name, 0)
            self.write("Lock", name, 0)

    def torque_off_all(self) -> list[str]:
        """Best effort, never raises: broadcast + sync write Torque_Enable=0, then confirm per motor.

        Returns the motors whose torque could not be confirmed off (e.g. one that stopped answering).
        """
        addr, _ = CONTROL_TABLE["Torque_Enable"]
        with contextlib.suppress(Exception):
            self._port.is_using = False
            self._ph.write1ByteTxOnly(self._port, scs.BROADCAST_ID, addr, 0)
        with contextlib.suppress(Exception):
            self.sync_write("Torque_Enable", {n: 0 for n in self.motors})
        unconfirmed = []
        for name in self.motors:
            try:
                if self.read("Torque_Enable", name, check_error_bits=False) != 0:
                    self.write("Torque_Enable", name, 0)
                    if self.read("Torque_Enable", name, check_error_bits=False) != 0:
                        unconfirmed.append(name)
            except Exception:
                unconfirmed.append(name)
        return unconfirmed

    def configure_lerobot(self) -> None:
        """LeRobot's SO-101 follower settings: fast replies, full acceleration, soft P, gentle gripper."""
        self.disable_torque()
        for name in self.motors:
            for register, value in LEROBOT_BUS_CONFIG.items():
                self.write(register, name, value)
            if name == "gripper":
                for register, value in LEROBOT_GRIPPER_CONFIG.items():
                    self.write(register, name, value)


__all__ = [
    "BusError",
    "PortNotFoundError",
    "PortBusyError",
    "BaudrateError",
    "MotorNotRespondingError",
    "ChecksumError",
    "MotorHardwareError",
    "MotorOverloadError",
    "MotorMismatchError",
    "FeetechBus",
    "MODEL_STS3215",
]
