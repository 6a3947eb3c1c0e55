"""The SO-101's Feetech bus on ``scservo_sdk``: ping/scan, read/write, sync read/write, torque, config.

Every communication failure becomes a named ``BusError`` (``errors``) that says which port/motor/register
failed; a failing serial port becomes ``PortLostError`` (``port``) after the bus has tried to turn torque off
on every motor it can still reach, and the message says plainly which motors it could not confirm. Every
Goal_Position write is checked against the arm's calibration first (the servos' own limit registers may be
at factory values, 0..4095), and speed/acceleration caps against the STS3215's register ranges.
"""

from __future__ import annotations

import contextlib
import errno
import time
from collections.abc import Iterable

import scservo_sdk as scs
import serial

from clon.robot.feetech.control_table import (
    BAUDRATES,
    CONTROL_TABLE,
    DEFAULT_BAUDRATE,
    MOTION_REGISTER_RANGES,
    Motor,
    RegisterValueError,
    check_motion_register,
    decode_register,
    encode_register,
)
from clon.robot.feetech.errors import (
    BaudrateError,
    BusError,
    ChecksumError,
    MotorHardwareError,
    MotorMismatchError,
    MotorNotRespondingError,
    PortBusyError,
    PortLostError,
    PortNotFoundError,
    TorqueOffError,
    check_error_byte,
    describe_fault,
    torque_report,
)
from clon.robot.feetech.port import PacketHandler, Port, broadcast_ping_packet, collect, collect_status, parse_pings
from clon.robot.motor_calibration import Calibration, CalibrationRangeError
from clon.robot.so101 import LEROBOT_BUS_CONFIG, LEROBOT_GRIPPER_CONFIG, SO101_MOTORS

# What the SDK's packet parser raises on a malformed status packet it did not reject (short params).
_PARSE_FAULTS = (IndexError, KeyError, TypeError, ValueError)


def _encoded(register: str, name: str, value: int) -> int:
    """The raw register word, or a named error (nothing sent) for a value the register cannot hold."""
    try:
        return encode_register(register, value)
    except ValueError as exc:
        raise RegisterValueError(f"motor {name!r}: {register}={value} cannot be written: {exc}") from None


class FeetechBus:
    """A bus of STS3215 motors addressed by name. Values are raw register values (ticks for positions)."""

    def __init__(
        self,
        port: str,
        motors: Iterable[Motor] = SO101_MOTORS,
        baudrate: int = DEFAULT_BAUDRATE,
        min_timeout_ms: float = 0.0,
        retries: int = 3,
        calibration: Calibration | None = None,
        clamp_goals: bool = False,
    ) -> None:
        """``calibration``: the arm's ranges; without one every Goal_Position write (and torque on) is refused.
        ``clamp_goals``: opt in to clamping out-of-range goals to the range instead of refusing them.
        ``retries``: extra attempts per motor after a missing or garbled status packet (LeRobot's
        ``FeetechMotorsBus`` retries reads the same way, ``num_retry``); a motor that fails them all raises
        and the bus turns torque off (see ``_op``). ``retry_counts``/``failure_counts`` keep the tally."""
        self.port_name = port
        self.motors: dict[str, Motor] = {m.name: m for m in motors}
        self.baudrate = int(baudrate)
        if isinstance(retries, bool) or not 0 <= int(retries) <= 10:
            raise BusError(f"retries={retries!r}: expected 0..10 extra attempts per motor")
        self.retries = int(retries)
        self.retry_counts: dict[str, int] = {n: 0 for n in self.motors}  # attempts repeated after a bad packet
        self.failure_counts: dict[str, int] = {n: 0 for n in self.motors}  # operations that used every retry
        self.calibration = calibration
        self.clamp_goals = bool(clamp_goals)
        self._port = Port(port, min_timeout_ms)
        self._ph = PacketHandler()
        self.connected = False
        self._stopping = False  # inside torque_off_all: a port fault there must not start another one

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

    def connect(self, check: bool = True, check_error_bits: bool = True) -> None:
        """Open the port and check that every expected motor answers with the expected model.

        ``check_error_bits=False`` accepts a motor whose status packets carry a hardware-error bit (a latched
        overload answers every packet with bit 5 until it is released): ``status`` must show such a motor and
        ``recover`` must reach it, so both connect this way.
        """
        self.open()
        self.connected = True
        if not check:
            return
        found: dict[str, int | None] = {}
        try:
            for name in self.motors:
                found[name] = self.ping(name, check_error_bits=check_error_bits)
        except MotorHardwareError as exc:  # the port stays open: the caller's disconnect turns torque off
            raise type(exc)(
                f"{exc}; `clon robot status --port {self.port_name}` shows every motor's error bits and "
                "`clon robot recover` releases an overload"
            ) from None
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

    def disconnect(self, disable_torque: bool = True) -> list[str]:
        """Close the port; torque is turned off first (LeRobot's default) so the arm is never left driven.

        Never raises; returns the motors whose torque-off could not be confirmed (see ``torque_report``).
        """
        unconfirmed: list[str] = []
        if not self._port.is_open and not self._port.lost:  # never opened, or closed cleanly
            self.connected = False
            return unconfirmed
        try:
            if disable_torque:
                unconfirmed = self.torque_off_all()
        finally:
            self._port.closePort()
            self.connected = False
        return unconfirmed

    def close_checked(self) -> None:
        """``disconnect`` that raises ``TorqueOffError`` when torque could not be confirmed off."""
        unconfirmed = self.disconnect()
        if unconfirmed:
            raise TorqueOffError(f"closing {self.port_name!r}: {torque_report(unconfirmed, self.motors)}")

    def __enter__(self) -> "FeetechBus":
        if not self.connected:
            self.connect()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close_checked()
        else:
            self.disconnect()

    # ---- guards ----------------------------------------------------------------------------------
    def _op(self, what: str, fn, stop_on_fail: bool = True):
        """One bus operation. A serial-port fault turns torque off everywhere reachable, then raises
        ``PortLostError`` saying whether that could be confirmed. A motor that stays silent or garbled after
        every retry (``stop_on_fail``; not for pings, whose silence is an answer) is a persistent fault: torque
        goes off on every motor that still answers, then the named error is raised with the torque report."""
        self._port.is_using = False  # a Ctrl-C inside the SDK leaves it set, and the SDK then refuses to send
        try:
            return fn()
        except PortLostError as exc:
            if exc.unconfirmed is not None or self._stopping:
                raise
            unconfirmed = self.torque_off_all()
            raise PortLostError(f"{what}: {exc}; {torque_report(unconfirmed, self.motors)}", unconfirmed) from None
        except (MotorNotRespondingError, ChecksumError) as exc:
            if not stop_on_fail or exc.unconfirmed is not None or self._stopping or not self.connected:
                raise
            unconfirmed = self.torque_off_all()
            err = type(exc)(f"{exc}; {torque_report(unconfirmed, self.motors)}")
            err.unconfirmed = unconfirmed
            raise err from None

    def _sdk(self, m: Motor, what: str, fn, *args):
        """Call the SDK; a malformed status packet its parser trips over becomes ``ChecksumError``."""
        try:
            return fn(*args)
        except _PARSE_FAULTS as exc:
            self._port.is_using = False
            raise ChecksumError(
                f"motor {m.name!r} (id {m.id}) sent a malformed status packet ({what}): {describe_fault(exc)}"
            ) from None

    def _goal(self, name: str, value: object) -> int:
        """A Goal_Position allowed by the calibration (refused, or clamped in opt-in clamp mode)."""
        if self.calibration is None:
            raise CalibrationRangeError(
                f"motor {name!r}: Goal_Position {value!r} refused: the bus has no calibration "
                "(FeetechBus(calibration=...)), so the arm's range is unknown"
            )
        return self.calibration.check_goal(name, value, clamp=self.clamp_goals)

    def _held_goal_in_range(self, name: str, tick: int, what: str) -> None:
        """Torque on drives the motor to ``tick``: refuse (never clamp: that would be a jump) if out of range."""
        if self.calibration is None:
            raise CalibrationRangeError(
                f"motor {name!r}: torque on refused: the bus has no calibration, so the arm's range is unknown"
            )
        try:
            self.calibration.check_goal(name, tick)
        except CalibrationRangeError as exc:
            raise CalibrationRangeError(
                f"{exc} ({what}); torque stays off: move the joint back into its range by hand"
            ) from None

    def _value(self, register: str, name: str, value: object) -> int:
        if register == "Goal_Position":
            return self._goal(name, value)
        if register in MOTION_REGISTER_RANGES:
            return check_motion_register(register, value)
        return int(value)  # type: ignore[arg-type]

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
        check_error_byte(m, what, error)

    def _retry(self, fn, name: str | None = None, attempts: int | None = None, prior: int = 0):
        """``fn`` tried up to ``attempts`` (default 1 + retries) times while the status packet is missing or
        garbled (``prior`` attempts already failed elsewhere); every repeat is counted for motor ``name``, and
        an exhausted budget as one failure."""
        attempts = self.retries + 1 if attempts is None else attempts
        last: BusError | None = None
        for k in range(attempts):
            if k and name in self.retry_counts:
                self.retry_counts[name] += 1
            try:
                return fn()
            except (MotorNotRespondingError, ChecksumError) as exc:
                last = exc
                time.sleep(0.002)
        assert last is not None
        if name in self.failure_counts:
            self.failure_counts[name] += 1
        if attempts + prior > 1:
            last = type(last)(f"{last} (after {attempts + prior} attempts)")
        raise last

    # ---- ping and scan ---------------------------------------------------------------------------
    def ping(self, motor: str | int, check_error_bits: bool = True) -> int | None:
        """Model number of the motor, or None if nothing answers; with ``check_error_bits`` an error bit in the
        reply raises ``MotorHardwareError``."""
        m = self._motor(motor)

        def once():
            model, result, error = self._sdk(m, "ping", self._ph.ping, self._port, m.id)
            if result == scs.COMM_RX_TIMEOUT:
                raise MotorNotRespondingError(f"motor id {m.id} did not answer a ping")
            self._check(m, "ping", result, error if check_error_bits else 0)
            return model

        try:
            return self._op(f"ping motor {m.name!r} (id {m.id})", lambda: self._retry(once, m.name), stop_on_fail=False)
        except MotorNotRespondingError:
            return None

    def broadcast_ping(self, wait_s: float = 0.05) -> dict[int, int]:
        """Ping id 0xFE and collect every status packet: {id: error byte}. No model numbers (protocol 0)."""
        return self._op("broadcast ping", lambda: parse_pings(collect(self._port, broadcast_ping_packet(), wait_s)))

    def scan(self) -> dict[int, int]:
        """All motors on the bus: {id: model number}."""
        ids = self.broadcast_ping()
        out: dict[int, int] = {}
        for mid in sorted(ids):
            model = self.ping(mid)
            if model is not None:
                out[mid] = model
        return out

    # ---- register read and write -----------------------------------------------------------------
    def read(self, register: str, motor: str | int, check_error_bits: bool = True) -> int:
        m = self._motor(motor)
        return self._op(f"read {register} of {m.name!r}", lambda: self._read_retrying(register, m, check_error_bits))

    def _read_retrying(self, register: str, m: Motor, check_error_bits: bool = True,
                       attempts: int | None = None, prior: int = 0) -> int:
        addr, size = CONTROL_TABLE[register]

        def once():
            data, result, error = self._sdk(m, f"read {register}", self._ph.readTxRx, self._port, m.id, addr, size)
            self._check(m, f"read {register}", result, error if check_error_bits else 0)
            return self._decode(m, register, data, size)

        return self._retry(once, m.name, attempts, prior)

    def _decode(self, m: Motor, register: str, data, size: int) -> int:
        """Register value from a read's status packet, whose LENGTH must be exactly ``size`` params + 2."""
        pkt = self._ph.last_rx
        got = pkt[3] - 2 if pkt is not None and len(pkt) > 3 else 0
        if got != size or data is None or len(data) < size:  # never the checksum byte or a 0 taken as data
            raise ChecksumError(
                f"motor {m.name!r} (id {m.id}) sent a {'short' if got < size else 'long'} status packet for "
                f"{register}: {got} of {size} byte(s)"
            )
        return decode_register(register, int.from_bytes(bytes(data[:size]), "little"))

    def write(self, register: str, motor: str | int, value: int) -> None:
        addr, size = CONTROL_TABLE[register]
        m = self._motor(motor)
        value = self._value(register, m.name, value)
        if register == "Torque_Enable" and value:
            self._held_goal_in_range(m.name, self.read("Goal_Position", m.name), "its stored Goal_Position")
        raw = list(_encoded(register, m.name, value).to_bytes(size, "little"))

        def once():
            result, error = self._sdk(m, f"write {register}", self._ph.writeTxRx, self._port, m.id, addr, size, raw)
            self._check(m, f"write {register}={value}", result, error)

        self._op(f"write {register}={value} to {m.name!r}", lambda: self._retry(once, m.name))

    def sync_read(self, register: str, motors: Iterable[str] | None = None,
                  check_error_bits: bool = True) -> dict[str, int]:
        """One SYNC_READ for all named motors; checks each status packet's error byte. A motor whose status
        packet is missing or garbled is re-read on its own (``retries`` more attempts, counted per motor), so
        one lost packet costs one motor a retry, not the whole group."""
        addr, size = CONTROL_TABLE[register]
        ms = [self._motor(n) for n in (motors if motors is not None else self.motors)]

        def run():
            ids = [m.id for m in ms]
            result = self._ph.syncReadTx(self._port, addr, size, ids, len(ids))
            if result != scs.COMM_SUCCESS:
                raise BusError(f"sync read {register} failed to send: {self._ph.getTxRxResult(result)}")
            got, garbled = collect_status(self._port, set(ids))
            out: dict[str, int] = {}
            failed: list[tuple[Motor, BusError]] = []
            for m in ms:
                if m.id not in got:
                    cls, why = (ChecksumError, "a corrupt") if m.id in garbled else (MotorNotRespondingError, "no")
                    failed.append((m, cls(f"motor {m.name!r} (id {m.id}) sent {why} status packet (sync read "
                                          f"{register}) on {self.port_name!r}")))
                    continue
                error, params = got[m.id]
                if check_error_bits:
                    check_error_byte(m, f"sync read {register}", error)
                if len(params) != size:
                    failed.append((m, ChecksumError(
                        f"motor {m.name!r} (id {m.id}) sent {len(params)} of {size} byte(s) for {register}")))
                    continue
                out[m.name] = decode_register(register, int.from_bytes(bytes(params), "little"))
            for m, exc in failed:
                if self.retries == 0:
                    if m.name in self.failure_counts:
                        self.failure_counts[m.name] += 1
                    raise exc
                if m.name in self.retry_counts:
                    self.retry_counts[m.name] += 1
                out[m.name] = self._read_retrying(register, m, check_error_bits, attempts=self.retries, prior=1)
            return {m.name: out[m.name] for m in ms}

        return self._op(f"sync read {register}", run)

    def sync_write(self, register: str, values: dict[str, int]) -> None:
        """One SYNC_WRITE (broadcast, no status packets). Every value is checked before anything is sent."""
        addr, size = CONTROL_TABLE[register]
        params = []
        for name, value in values.items():
            m = self._motor(name)
            raw = _encoded(register, m.name, self._value(register, m.name, value))
            params.append((m.id, list(raw.to_bytes(size, "little"))))
        if register == "Torque_Enable" and any(values.values()):
            raise BusError("sync write Torque_Enable=1 is not allowed: use enable_torque(), which holds the pose")

        def send():
            group = scs.GroupSyncWrite(self._port, self._ph, addr, size)
            for mid, raw in params:
                group.addParam(mid, raw)
            result = group.txPacket()
            if result != scs.COMM_SUCCESS:
                raise BusError(f"sync write {register} failed: {self._ph.getTxRxResult(result)}")

        self._op(f"sync write {register}", send)

    # ---- torque and configuration ----------------------------------------------------------------
    def enable_torque(self, motors: Iterable[str] | None = None) -> dict[str, int]:
        """Torque on, holding the current pose: Goal_Position = Present_Position first, so enabling never makes
        the arm jump to a stale goal. Refused if a joint is outside its calibrated range. Returns the held goals."""
        names = list(motors if motors is not None else self.motors)
        present = self.sync_read("Present_Position", names)
        for name, tick in present.items():
            self._held_goal_in_range(name, tick, "where the joint is now")
        self.sync_write("Goal_Position", present)
        for name in names:
            self.write("Torque_Enable", name, 1)
            self.write("Lock", name, 1)
        return present

    def disable_torque(self, motors: Iterable[str] | None = None) -> None:
        for name in motors if motors is not None else self.motors:
            self.write("Torque_Enable", name, 0)
            self.write("Lock", name, 0)

    def torque_off_all(self) -> list[str]:
        """Best effort, never raises: broadcast + sync write Torque_Enable=0, then confirm per motor.

        A port that failed is reopened once (a USB adapter that came back). Returns the motors whose torque
        could not be confirmed off (one that stopped answering, or all of them when the port is gone).
        """
        if self._stopping:
            return list(self.motors)
        self._stopping = True
        try:
            addr, _ = CONTROL_TABLE["Torque_Enable"]
            for _ in range(2):
                if self._port.lost and not self._reopen():
                    break
                try:
                    self._port.is_using = False
                    self._ph.write1ByteTxOnly(self._port, scs.BROADCAST_ID, addr, 0)
                    self.sync_write("Torque_Enable", {n: 0 for n in self.motors})
                    break
                except Exception:
                    continue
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
        finally:
            self._stopping = False
            self._port.is_using = False

    def _reopen(self) -> bool:
        try:
            self._port.closePort()
            self._port.baudrate = self.baudrate
            return bool(self._port.openPort())
        except Exception:
            return False

    def configure_lerobot(self) -> None:
        """LeRobot's SO-101 follower settings: fast replies, full acceleration, soft P, gentle gripper."""
        self.disable_torque()
        for name in self.motors:
            for register, value in LEROBOT_BUS_CONFIG.items():
                self.write(register, name, value)
            if name == "gripper":
                for register, value in LEROBOT_GRIPPER_CONFIG.items():
                    self.write(register, name, value)


__all__ = ["FeetechBus"]
