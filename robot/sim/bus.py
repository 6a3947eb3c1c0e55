"""A simulated STS3215 bus on a pseudo-terminal, speaking the real Feetech protocol 0.

The real ``scservo_sdk`` (which opens the port with pyserial) talks to it unchanged, so the bus code,
the motor calibration procedure and pick-and-place run end to end without hardware. Each motor keeps its
control table in memory; goals are approached at a finite speed; faults can be injected (a silent
motor, corrupt checksums, the overload bit), immediately or after a number of goal writes so that a
fault can strike mid-motion. The motors' state lives as long as the ``SimBus`` (for ``clon robot
sim-bus``, its process): like a real arm it outlives the programs that open its port, so a fault latched
while one process drove the arm is still there when the next one connects. ``unplug()`` pulls the
virtual USB cable (the pty goes away, as a real adapter's tty does), and ``reply_filter`` lets a test
corrupt, truncate or replace the replies (fuzzing).
``set_link(loss, corrupt)`` makes the cable lossy: each status packet a motor sends is dropped or has its
checksum garbled with that probability (per motor or for all), the "no status packet" / "incorrect status
packet" reads SO-101 owners meet on real buses. ``set_obstacle`` puts something rigid in a joint's way: the motor stalls there and its Present_Load rises with
the position error up to its Torque_Limit; past Overload_Torque for Protection_Time the simulated servo trips
its overload protection (Status bit 5, torque off) as an STS3215 does, and writing Torque_Enable=0 releases a
trip whose cause is gone. ``time_scale`` runs the motors' clock faster than the wall clock, so tests can use real STS3215 speed
caps (<= 3400 ticks/s) and still finish quickly.
"""

from __future__ import annotations

import os
import random
import select
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field

from clon.robot.feetech.bus import FeetechBus
from clon.robot.feetech.control_table import (
    CONTROL_TABLE,
    DEFAULT_BAUDRATE,
    ERRBIT_OVERLOAD,
    FACTORY_DEFAULTS,
    RESOLUTION,
    TABLE_SIZE,
    Motor,
    decode_register,
    encode_register,
)
from clon.robot.motor_calibration import write_to_bus
from clon.robot.so101 import SO101_MOTORS

INST_PING, INST_READ, INST_WRITE, INST_SYNC_READ, INST_SYNC_WRITE = 1, 2, 3, 0x82, 0x83
BROADCAST_ID = 0xFE
# "overload": the error stays until a power cycle (``clear_faults``); "tripped": the servo's overload protection
# has tripped and stays latched (Status bit 5, torque off) until Torque_Enable=0 is written, as an STS3215's does
FAULTS = ("silent", "bad_checksum", "overload", "tripped")
LOAD_PER_TICK = 25.0  # Present_Load units (0.1 %) per tick of position error a stalled servo cannot close
DEFAULT_SPEED = 3000.0  # ticks/s when Goal_Velocity is 0 (about 260 deg/s, an unloaded STS3215 at 12 V)


def checksum(body: bytes | list[int]) -> int:
    """Feetech checksum over ID..last param: ~sum & 0xFF."""
    return (~sum(body)) & 0xFF


def status_packet(motor_id: int, error: int, params: bytes = b"") -> bytes:
    body = bytes([motor_id, len(params) + 2, error]) + bytes(params)
    return b"\xff\xff" + body + bytes([checksum(body)])


@dataclass
class SimMotor:
    """One simulated STS3215: memory, the raw encoder angle, active faults."""

    id: int
    model: int
    actual: float  # raw encoder ticks (before Homing_Offset), 0..4095
    mem: bytearray = field(default_factory=lambda: bytearray(TABLE_SIZE))
    faults: set[str] = field(default_factory=set)
    goal_writes: int = 0
    free: tuple[float, float] = (0.0, float(RESOLUTION - 1))  # Present_Position range not blocked by an obstacle
    over_s: float = 0.0  # how long the load has been past Overload_Torque

    def get(self, name: str) -> int:
        addr, size = CONTROL_TABLE[name]
        return decode_register(name, int.from_bytes(self.mem[addr : addr + size], "little"))

    def set(self, name: str, value: int) -> None:
        addr, size = CONTROL_TABLE[name]
        self.mem[addr : addr + size] = encode_register(name, value).to_bytes(size, "little")

    def present(self) -> int:
        """Present_Position = actual - Homing_Offset, wrapped into one turn."""
        return int(round(self.actual - self.get("Homing_Offset"))) % RESOLUTION


class SimBus:
    """STS3215 motors behind a pty. ``start()`` returns the device path to open (e.g. ``/dev/pts/3``)."""

    def __init__(
        self,
        motors: tuple[Motor, ...] = SO101_MOTORS,
        baudrate: int = DEFAULT_BAUDRATE,
        speed: float = DEFAULT_SPEED,
        initial_ticks: dict[int, float] | None = None,
        time_scale: float = 1.0,
    ) -> None:
        self.baudrate = baudrate
        self.speed = float(speed)
        self.time_scale = float(time_scale)
        # bytes the motors would send -> bytes that reach the host (a test's corruption); None = unchanged
        self.reply_filter: Callable[[bytes], bytes] | None = None
        self.motors: dict[int, SimMotor] = {}
        for m in motors:
            sm = SimMotor(m.id, m.model, float((initial_ticks or {}).get(m.id, RESOLUTION // 2)))
            for name, value in FACTORY_DEFAULTS.items():
                sm.set(name, value)
            sm.set("ID", m.id)
            sm.set("Model_Number", m.model)
            sm.set("Goal_Position", sm.present())
            self.motors[m.id] = sm
        self.goal_log: list[tuple[int, int]] = []  # (motor id, Goal_Position) for every accepted goal
        self.packets_seen = 0
        self.link: dict[int, tuple[float, float]] = {}  # motor id -> (loss, corrupt) probability per status packet
        self.dropped = self.garbled = 0
        self._rng = random.Random(0)
        self._pending: list[tuple[int, str, int]] = []  # (motor id, fault, at goal_writes)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = -1
        self._last = time.monotonic()
        self.port = ""

    # ---- lifecycle -------------------------------------------------------------------------------
    def start(self) -> str:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._thread = threading.Thread(target=self._serve, name="sts3215-sim", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1

    def unplug(self) -> None:
        """Pull the cable mid-use: the motors stop listening and the pty disappears (reads/writes on the
        host side fail with EIO, tcdrain/tcflush with termios.error), as when a USB adapter is unplugged."""
        self.stop()

    def __enter__(self) -> "SimBus":
        if not self.port:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def calibrated_bus(self, calibration, **bus_options):
        """A ``FeetechBus`` connected to this simulator with ``calibration`` written to its motors, as
        ``clon robot calibrate --write-calibration`` leaves a real arm (the pre-flight check compares them)."""
        bus = FeetechBus(self.port, calibration=calibration, **bus_options)
        bus.connect()
        write_to_bus(calibration, bus)
        return bus

    # ---- test hooks ------------------------------------------------------------------------------
    def inject(self, motor_id: int, fault: str, after_goal_writes: int = 0) -> None:
        """Turn on ``fault`` for a motor now, or once it has received ``after_goal_writes`` more goals."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; expected one of {FAULTS}")
        with self._lock:
            m = self.motors[motor_id]
            if after_goal_writes <= 0:
                self._activate(m, fault)
            else:
                self._pending.append((motor_id, fault, m.goal_writes + after_goal_writes))

    def set_link(self, loss: float = 0.0, corrupt: float = 0.0, motor_id: int | None = None,
                 seed: int | None = None) -> None:
        """Drop (``loss``) or garble (``corrupt``) each status packet of one motor (or all) with that probability."""
        if not (0.0 <= loss <= 1.0 and 0.0 <= corrupt <= 1.0 and loss + corrupt <= 1.0):
            raise ValueError(f"loss {loss} and corrupt {corrupt} must be probabilities with loss + corrupt <= 1")
        with self._lock:
            if seed is not None:
                self._rng.seed(seed)
            for mid in (self.motors if motor_id is None else [motor_id]):
                self.link[mid] = (float(loss), float(corrupt))

    def set_obstacle(self, motor_id: int, lo: float | None = None, hi: float | None = None) -> None:
        """Block a joint outside [lo, hi] Present_Position ticks (a rigid object, a table); None = no limit."""
        with self._lock:
            self.motors[motor_id].free = (0.0 if lo is None else float(lo), RESOLUTION - 1.0 if hi is None else float(hi))

    def clear_faults(self) -> None:
        with self._lock:
            self._pending.clear()
            for m in self.motors.values():
                m.faults.clear()
                m.set("Status", 0)

    def register(self, motor_id: int, name: str) -> int:
        with self._lock:
            self._advance()
            return self.motors[motor_id].get(name)

    def move_by_hand(self, motor_id: int, present_ticks: float) -> None:
        """Set where a (torque-off) motor is, in Present_Position ticks: a person moving the arm."""
        with self._lock:
            m = self.motors[motor_id]
            m.actual = float(present_ticks + m.get("Homing_Offset")) % RESOLUTION

    def settle(self) -> None:
        """Jump every torque-on motor to its goal (tests that do not care about travel time)."""
        with self._lock:
            for m in self.motors.values():
                if m.get("Torque_Enable") and "overload" not in m.faults and "silent" not in m.faults:
                    m.actual = float(self._clamped_goal(m) + m.get("Homing_Offset")) % RESOLUTION

    # ---- physics ---------------------------------------------------------------------------------
    @staticmethod
    def _clamped_goal(m: SimMotor) -> int:
        goal = m.get("Goal_Position")
        lo, hi = m.get("Min_Position_Limit"), m.get("Max_Position_Limit")
        if lo or hi:  # the servo itself clamps goals to its position limits (0/0 = multi-turn: none)
            goal = min(max(goal, lo), hi)
        return goal

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._last = (now - self._last) * self.time_scale, now
        for m in self.motors.values():
            moving = 0
            if m.get("Torque_Enable") and "overload" not in m.faults and "silent" not in m.faults:
                goal, present = self._clamped_goal(m), m.present()
                lo, hi = m.free
                reach = min(max(goal, lo), hi) if lo <= present <= hi else goal  # a stall at the obstacle
                err = reach - present
                v = m.get("Goal_Velocity")
                speed = float(abs(v)) if v else self.speed
                stepsize = speed * dt
                if abs(err) <= stepsize:
                    m.actual += err
                elif err:
                    m.actual += stepsize if err > 0 else -stepsize
                    moving = 1
                m.actual %= RESOLUTION
                self._load(m, goal - reach, moving, dt)
            else:
                m.set("Present_Load", 0)
                m.set("Present_Current", 0)
            m.set("Present_Position", m.present())
            m.set("Moving", moving)

    @staticmethod
    def _load(m: SimMotor, err: float, moving: int, dt: float) -> None:
        """Present_Load (0.1 % of max torque) of a position servo: proportional to the error an obstacle keeps
        it from closing (``err``),
        capped by Torque_Limit; the servo's overload protection trips after Protection_Time (10 ms units) past
        Overload_Torque (%), as the STS3215's registers 34-36 describe."""
        raw = min(abs(err) * LOAD_PER_TICK + (50 if moving else 5), m.get("Torque_Limit"), 1000)  # 5 % / 0.5 % free
        m.set("Present_Load", int(raw) if err >= 0 else -int(raw))
        m.set("Present_Current", int(raw * 0.4))  # 6.5 mA units: ~2.6 A at full torque, a 12 V STS3215's stall
        if raw >= m.get("Overload_Torque") * 10:
            m.over_s += dt
            if m.over_s >= m.get("Protection_Time") * 0.01:
                m.faults.add("tripped")
                m.set("Status", m.get("Status") | ERRBIT_OVERLOAD)
                m.set("Torque_Enable", 0)
        else:
            m.over_s = 0.0

    def _activate(self, m: SimMotor, fault: str) -> None:
        m.faults.add(fault)
        if fault in ("overload", "tripped"):  # the servo's protection unloads the motor and reports it
            m.set("Status", m.get("Status") | ERRBIT_OVERLOAD)
            m.set("Torque_Enable", 0)

    def _error_byte(self, m: SimMotor) -> int:
        return ERRBIT_OVERLOAD if m.faults & {"overload", "tripped"} else 0

    # ---- protocol --------------------------------------------------------------------------------
    def _baud_matches(self) -> bool:
        want = getattr(termios, f"B{self.baudrate}", None)
        try:
            attrs = termios.tcgetattr(self._master)
        except termios.error:
            return True
        return want is None or attrs[4] == want

    def _reply(self, m: SimMotor, params: bytes = b"") -> bytes:
        if "silent" in m.faults:
            return b""
        pkt = bytearray(status_packet(m.id, self._error_byte(m), params))
        if "bad_checksum" in m.faults:
            pkt[-1] ^= 0x5A
        loss, corrupt = self.link.get(m.id, (0.0, 0.0))
        if loss or corrupt:
            r = self._rng.random()
            if r < loss:
                self.dropped += 1
                return b""
            if r < loss + corrupt:
                self.garbled += 1
                pkt[-1] ^= 0x5A
        return bytes(pkt)

    def _write_mem(self, m: SimMotor, addr: int, data: bytes) -> None:
        if "silent" in m.faults:
            return
        torque_addr = CONTROL_TABLE["Torque_Enable"][0]
        if "tripped" in m.faults and addr <= torque_addr < addr + len(data) and data[torque_addr - addr] == 0:
            m.faults.discard("tripped")  # torque off releases a tripped overload protection
            m.over_s = 0.0
            m.set("Status", m.get("Status") & ~ERRBIT_OVERLOAD)
        if m.faults & {"overload", "tripped"} and addr <= torque_addr < addr + len(data):
            data = bytearray(data)
            data[CONTROL_TABLE["Torque_Enable"][0] - addr] = 0  # stays unloaded until the fault clears
        m.mem[addr : addr + len(data)] = data
        goal_addr = CONTROL_TABLE["Goal_Position"][0]
        if addr <= goal_addr and goal_addr + 2 <= addr + len(data):
            m.goal_writes += 1
            self.goal_log.append((m.id, m.get("Goal_Position")))
            for pid, fault, at in list(self._pending):
                if pid == m.id and m.goal_writes >= at:
                    self._activate(m, fault)
                    self._pending.remove((pid, fault, at))
        if addr <= CONTROL_TABLE["Homing_Offset"][0] < addr + len(data):
            pass  # Present_Position follows from the new offset at the next _advance

    def _read_mem(self, m: SimMotor, addr: int, length: int) -> bytes:
        return bytes(m.mem[addr : addr + length])

    def handle(self, pkt: bytes) -> bytes:
        """One instruction packet (already checksum-verified) -> the bytes the motors send back."""
        motor_id, inst, params = pkt[2], pkt[4], pkt[5:-1]
        self.packets_seen += 1
        with self._lock:
            self._advance()
            targets = list(self.motors.values()) if motor_id == BROADCAST_ID else (
                [self.motors[motor_id]] if motor_id in self.motors else []
            )
            out = bytearray()
            if inst == INST_PING:
                for m in targets:
                    out += self._reply(m)
            elif inst == INST_READ and len(params) == 2 and motor_id != BROADCAST_ID:
                for m in targets:
                    if "silent" not in m.faults:
                        out += self._reply(m, self._read_mem(m, params[0], params[1]))
            elif inst == INST_WRITE and len(params) >= 2:
                for m in targets:
                    self._write_mem(m, params[0], bytes(params[1:]))
                    if motor_id != BROADCAST_ID:
                        out += self._reply(m)
            elif inst == INST_SYNC_READ and len(params) >= 2:
                addr, length = params[0], params[1]
                for mid in params[2:]:
                    m = self.motors.get(mid)
                    if m is not None:
                        out += self._reply(m, self._read_mem(m, addr, length))
            elif inst == INST_SYNC_WRITE and len(params) >= 2:
                addr, length = params[0], params[1]
                body = params[2:]
                for i in range(0, len(body) - length, length + 1):
                    m = self.motors.get(body[i])
                    if m is not None:
                        self._write_mem(m, addr, bytes(body[i + 1 : i + 1 + length]))
            self._advance()
            return bytes(out)

    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.02)
            except (OSError, ValueError):
                return
            if not ready:
                with self._lock:
                    self._advance()
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:
                return
            buf += chunk
            if not self._baud_matches():  # at the wrong baud rate the motors hear only noise
                buf.clear()
                continue
            while True:
                start = buf.find(b"\xff\xff")
                if start < 0:
                    buf.clear() if buf[-1:] != b"\xff" else None
                    break
                del buf[:start]
                if len(buf) < 4:
                    break
                total = buf[3] + 4
                if len(buf) < total:
                    break
                pkt = bytes(buf[:total])
                if checksum(pkt[2:-1]) != pkt[-1]:  # a corrupt instruction is ignored, as on hardware
                    del buf[:2]
                    continue
                del buf[:total]
                reply = self.handle(pkt)
                if self.reply_filter is not None:
                    reply = self.reply_filter(reply)
                if reply:
                    try:
                        os.write(self._master, reply)
                    except OSError:
                        return

