"""Servo telemetry (``clon robot status``) and the pre-flight check run before any motion.

One pass of sync reads gives, per motor: position, temperature, voltage, load, current, moving flag, torque,
the latched hardware-error bits (Status register 65, the same bits as a status packet's error byte) and the
bus's retry tally. ``preflight`` refuses to move when a motor is too hot, its supply voltage is out of range,
it has a latched error, or the motor calibration file does not match what the motors store; every problem names
the motor and the value.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from clon.errors import ClonError
from clon.robot.motor_calibration import Calibration
from clon.robot.feetech.control_table import (
    CURRENT_UNIT_MA,
    ERROR_BITS,
    LOAD_UNIT_PCT,
    VOLTAGE_UNIT_V,
)
from clon.robot.so101 import SUPPLY_VOLTAGE_RANGE_V, TEMPERATURE_MARGIN_C

class PreflightError(ClonError):
    """The arm is not fit to move (temperature, voltage, a latched error, a calibration for another arm)."""


def error_bits(status: int) -> list[str]:
    """Names of the set hardware-error bits of a Status register / status-packet error byte."""
    return [name for bit, name in ERROR_BITS if status & bit] + ([hex(status)] if status & ~0x2F else [])


@dataclass
class MotorTelemetry:
    id: int
    position: int  # ticks
    temperature_c: int
    voltage_v: float
    load_pct: float  # signed, % of the maximum torque
    current_ma: float
    moving: bool
    torque: bool
    errors: list[str]
    retries: int
    failures: int
    max_temperature_c: int
    min_voltage_v: float
    max_voltage_v: float


_REGISTERS = ("Present_Position", "Present_Temperature", "Present_Voltage", "Present_Load", "Present_Current",
              "Moving", "Torque_Enable", "Status", "Max_Temperature_Limit", "Min_Voltage_Limit", "Max_Voltage_Limit")


def read_telemetry(bus) -> dict[str, MotorTelemetry]:
    """One snapshot of every motor (one sync read per register)."""
    r = {reg: bus.sync_read(reg, check_error_bits=False) for reg in _REGISTERS}  # report errors, not raise
    out = {}
    for name, m in bus.motors.items():
        out[name] = MotorTelemetry(
            id=m.id,
            position=r["Present_Position"][name],
            temperature_c=r["Present_Temperature"][name],
            voltage_v=round(r["Present_Voltage"][name] * VOLTAGE_UNIT_V, 1),
            load_pct=round(r["Present_Load"][name] * LOAD_UNIT_PCT, 1),
            current_ma=round(r["Present_Current"][name] * CURRENT_UNIT_MA, 1),
            moving=bool(r["Moving"][name]),
            torque=bool(r["Torque_Enable"][name]),
            errors=error_bits(r["Status"][name]),
            retries=bus.retry_counts.get(name, 0),
            failures=bus.failure_counts.get(name, 0),
            max_temperature_c=r["Max_Temperature_Limit"][name],
            min_voltage_v=round(r["Min_Voltage_Limit"][name] * VOLTAGE_UNIT_V, 1),
            max_voltage_v=round(r["Max_Voltage_Limit"][name] * VOLTAGE_UNIT_V, 1),
        )
    return out


def format_table(tel: dict[str, MotorTelemetry]) -> str:
    head = f"{'motor':14s} {'id':>2s} {'pos':>5s} {'temp':>6s} {'volt':>6s} {'load':>7s} {'current':>9s} " \
           f"{'moving':>6s} {'torque':>6s} {'retries':>7s}  errors"
    lines = [head]
    for name, t in tel.items():
        lines.append(
            f"{name:14s} {t.id:2d} {t.position:5d} {t.temperature_c:4d} C {t.voltage_v:5.1f}V {t.load_pct:6.1f}% "
            f"{t.current_ma:7.1f}mA {'yes' if t.moving else 'no':>6s} {'on' if t.torque else 'off':>6s} "
            f"{t.retries:7d}  {','.join(t.errors) or '-'}"
        )
    return "\n".join(lines)


def to_json(tel: dict[str, MotorTelemetry]) -> str:
    return json.dumps({name: asdict(t) for name, t in tel.items()}, indent=2)


def preflight_problems(tel: dict[str, MotorTelemetry], supply_v: tuple[float, float] = SUPPLY_VOLTAGE_RANGE_V,
                       margin_c: int = TEMPERATURE_MARGIN_C) -> list[str]:
    """Every reason not to move, one line each naming the motor and the value (empty: fit to move)."""
    problems = []
    for name, t in tel.items():
        who = f"motor {name!r} (id {t.id})"
        hot = t.max_temperature_c - margin_c
        if t.temperature_c >= hot:
            problems.append(f"{who}: temperature {t.temperature_c} C >= {hot} C (its limit {t.max_temperature_c} C "
                            f"- {margin_c} C margin); let it cool")
        lo, hi = max(supply_v[0], t.min_voltage_v), min(supply_v[1], t.max_voltage_v)
        if not lo <= t.voltage_v <= hi:
            problems.append(f"{who}: supply voltage {t.voltage_v:.1f} V outside {lo:.1f}..{hi:.1f} V "
                            "(the follower's STS3215 need the 12 V supply)")
        if t.errors:
            problems.append(f"{who}: latched hardware error {','.join(t.errors)}; run `clon robot recover`")
    return problems


def calibration_problems(cal: Calibration, bus) -> list[str]:
    """Differences between the calibration file and the offsets/limits the motors store."""
    out = []
    for name, c in cal.motors.items():
        if name not in bus.motors:
            continue
        for register, want in (("Homing_Offset", c.homing_offset), ("Min_Position_Limit", c.range_min),
                               ("Max_Position_Limit", c.range_max)):
            got = bus.read(register, name, check_error_bits=False)  # a latched error is reported above
            if got != want:
                out.append(f"motor {name!r} (id {c.id}): {register} is {got} on the bus, {want} in {cal.source}")
    return out


def preflight(bus, cal: Calibration | None = None, **limits) -> dict[str, MotorTelemetry]:
    """Refuse (``PreflightError`` listing every problem) unless every motor is fit to move; returns the snapshot."""
    tel = read_telemetry(bus)
    problems = preflight_problems(tel, **limits)
    if cal is not None:
        problems += calibration_problems(cal, bus)
    if problems:
        raise PreflightError("pre-flight check failed, nothing moved: " + "; ".join(problems))
    return tel
