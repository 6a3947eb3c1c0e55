"""The Feetech STS3215 control table, as data (the SO-101's motor layout is in ``so101``).

Kept as plain data (LeRobot's ``motors/`` model) so the real bus, the simulator and the tests read one
source of truth: name -> (address, size in bytes). Addresses follow the STS3215 memory table of the
Feetech SMS/STS datasheet, as in LeRobot's ``lerobot/motors/feetech/tables.py``
(``STS_SMS_SERIES_CONTROL_TABLE``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from clon.errors import ClonError

MODEL_STS3215 = 777
RESOLUTION = 4096  # ticks per turn
MAX_TICK = RESOLUTION - 1  # 4095, the denominator LeRobot uses for degrees
DEFAULT_BAUDRATE = 1_000_000
PROTOCOL_VERSION = 0  # Feetech "protocol 0" = little-endian words (SCS_END = 0)
BAUDRATES = (1_000_000, 500_000, 250_000, 128_000, 115_200, 57_600, 38_400, 19_200)
# Value stored at Baud_Rate (address 6) for each rate, as in the STS manual.
BAUD_CODE = {1_000_000: 0, 500_000: 1, 250_000: 2, 128_000: 3, 115_200: 4, 57_600: 5, 38_400: 6, 19_200: 7}

# name: (address, n_bytes). EPROM first (persisted, needs Lock=0 to write), then SRAM.
CONTROL_TABLE: dict[str, tuple[int, int]] = {
    "Firmware_Major_Version": (0, 1),
    "Firmware_Minor_Version": (1, 1),
    "Model_Number": (3, 2),
    "ID": (5, 1),
    "Baud_Rate": (6, 1),
    "Return_Delay_Time": (7, 1),
    "Response_Status_Level": (8, 1),
    "Min_Position_Limit": (9, 2),
    "Max_Position_Limit": (11, 2),
    "Max_Temperature_Limit": (13, 1),
    "Max_Voltage_Limit": (14, 1),
    "Min_Voltage_Limit": (15, 1),
    "Max_Torque_Limit": (16, 2),
    "Phase": (18, 1),
    "Unloading_Condition": (19, 1),
    "LED_Alarm_Condition": (20, 1),
    "P_Coefficient": (21, 1),
    "D_Coefficient": (22, 1),
    "I_Coefficient": (23, 1),
    "Minimum_Startup_Force": (24, 2),
    "CW_Dead_Zone": (26, 1),
    "CCW_Dead_Zone": (27, 1),
    "Protection_Current": (28, 2),
    "Angular_Resolution": (30, 1),
    "Homing_Offset": (31, 2),
    "Operating_Mode": (33, 1),
    "Protective_Torque": (34, 1),
    "Protection_Time": (35, 1),
    "Overload_Torque": (36, 1),
    # SRAM
    "Torque_Enable": (40, 1),
    "Acceleration": (41, 1),
    "Goal_Position": (42, 2),
    "Goal_Time": (44, 2),
    "Goal_Velocity": (46, 2),
    "Torque_Limit": (48, 2),
    "Lock": (55, 1),
    "Present_Position": (56, 2),
    "Present_Velocity": (58, 2),
    "Present_Load": (60, 2),
    "Present_Voltage": (62, 1),
    "Present_Temperature": (63, 1),
    "Status": (65, 1),
    "Moving": (66, 1),
    "Present_Current": (69, 2),
    "Maximum_Acceleration": (85, 1),
}
EPROM_END = 40  # addresses below this are EPROM
TABLE_SIZE = 128

# Registers stored sign-magnitude: name -> index of the sign bit. Homing_Offset (bit 11) and the velocities
# (bit 15) as in LeRobot's ``lerobot/motors/feetech/tables.py`` (``STS_SMS_SERIES_ENCODINGS_TABLE``); the
# positions (bit 15) as in the Feetech SMS/STS datasheet and its SCServo SDK (``SMS_STS`` position read/write).
SIGN_BITS: dict[str, int] = {
    "Homing_Offset": 11,
    "Present_Load": 10,  # bit 10 = direction (Feetech SMS/STS memory table, address 60; SDK ``ReadLoad``)
    "Goal_Position": 15,
    "Goal_Velocity": 15,
    "Present_Position": 15,
    "Present_Velocity": 15,
}

# Values the motion registers accept on the STS3215 (Feetech SMS/STS memory table, e-manual "FT-SMS-STS":
# address 41 Acceleration 0-254 in units of 100 step/s^2, address 46 running speed 0-3400 step/s, as in
# Feetech's SCServo example ``WritePosEx(1, 4095, 3400, 50)``). In both registers 0 means "no limit"
# (full speed / no ramp), so a cap of 0 is refused rather than sent: the lower bound here is 1.
MOTION_REGISTER_RANGES: dict[str, tuple[int, int, str]] = {
    "Goal_Velocity": (1, 3400, "ticks/s"),
    "Acceleration": (1, 254, "x 100 ticks/s^2"),
}


class RegisterValueError(ClonError):
    """A speed/acceleration cap the STS3215 register cannot take, or one (0) that would mean "no limit"."""


def check_motion_register(name: str, value: object) -> int:
    """The value as an int if ``name`` (Goal_Velocity/Acceleration) accepts it as a cap; else a named error."""
    lo, hi, unit = MOTION_REGISTER_RANGES[name]
    bad = isinstance(value, bool) or not isinstance(value, (int, float))
    if bad or not math.isfinite(value) or int(value) != value:
        raise RegisterValueError(f"{name}: {value!r} is not an integer; the STS3215 takes {lo}..{hi} ({unit})")
    v = int(value)
    if not lo <= v <= hi:
        zero = " (0 would mean no limit at all on the STS3215)" if v == 0 else ""
        raise RegisterValueError(f"{name}: {v} is outside the STS3215's {lo}..{hi} ({unit}){zero}")
    return v


# Units of the telemetry registers (Feetech SMS/STS memory table): Present_Voltage 0.1 V, Present_Temperature
# 1 deg C, Present_Load 0.1 % of the maximum torque (sign bit 10), Present_Current 6.5 mA, the limit registers
# Max/Min_Voltage_Limit 0.1 V and Max_Temperature_Limit 1 deg C.
VOLTAGE_UNIT_V = 0.1
LOAD_UNIT_PCT = 0.1
CURRENT_UNIT_MA = 6.5

# Status-packet error byte (and the Status register 65) bits.
ERRBIT_VOLTAGE = 1
ERRBIT_ANGLE = 2
ERRBIT_OVERHEAT = 4
ERRBIT_OVERCURRENT = 8
ERRBIT_OVERLOAD = 32
# Their names, in the order a message gives them (the one that stops the arm first).
ERROR_BITS = (
    (ERRBIT_OVERLOAD, "overload"),
    (ERRBIT_OVERHEAT, "overheat"),
    (ERRBIT_OVERCURRENT, "over-current"),
    (ERRBIT_VOLTAGE, "input voltage"),
    (ERRBIT_ANGLE, "angle sensor"),
)

# Factory defaults of one STS3215 as shipped (only the registers the code reads matter).
FACTORY_DEFAULTS: dict[str, int] = {
    "Firmware_Major_Version": 3,
    "Firmware_Minor_Version": 10,
    "Model_Number": MODEL_STS3215,
    "Baud_Rate": 0,
    "Return_Delay_Time": 250,
    "Response_Status_Level": 1,
    "Min_Position_Limit": 0,
    "Max_Position_Limit": MAX_TICK,
    "Max_Temperature_Limit": 70,
    "Max_Voltage_Limit": 140,
    "Min_Voltage_Limit": 40,
    "Max_Torque_Limit": 1000,
    "Unloading_Condition": 44,
    "LED_Alarm_Condition": 47,
    "P_Coefficient": 32,
    "D_Coefficient": 32,
    "I_Coefficient": 0,
    "Protection_Current": 500,
    "Angular_Resolution": 1,
    "Homing_Offset": 0,
    "Operating_Mode": 0,
    "Protective_Torque": 20,
    "Protection_Time": 200,
    "Overload_Torque": 80,
    "Torque_Enable": 0,
    "Acceleration": 0,
    "Torque_Limit": 1000,
    "Lock": 1,
    "Present_Voltage": 120,
    "Present_Temperature": 30,
    "Maximum_Acceleration": 0,
}


@dataclass(frozen=True)
class Motor:
    """One servo of the arm: bus id, LeRobot name, model."""

    id: int
    name: str
    model: int = MODEL_STS3215


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    """Signed int -> Feetech sign-magnitude word (bit ``sign_bit`` set for negatives)."""
    magnitude = abs(int(value))
    if magnitude >= (1 << sign_bit):
        raise ValueError(f"value {value} does not fit a sign-magnitude field with sign bit {sign_bit}")
    return (magnitude | (1 << sign_bit)) if value < 0 else magnitude


def decode_sign_magnitude(raw: int, sign_bit: int) -> int:
    """Feetech sign-magnitude word -> signed int."""
    magnitude = raw & ((1 << sign_bit) - 1)
    return -magnitude if raw & (1 << sign_bit) else magnitude


def encode_register(name: str, value: int) -> int:
    """User value -> raw register value (applies the sign encoding where the register has one)."""
    _, size = CONTROL_TABLE[name]
    if name in SIGN_BITS:
        return encode_sign_magnitude(value, SIGN_BITS[name])
    if not 0 <= int(value) < (1 << (8 * size)):
        raise ValueError(f"{name}: value {value} out of range for {size} byte(s)")
    return int(value)


def decode_register(name: str, raw: int) -> int:
    if name in SIGN_BITS:
        return decode_sign_magnitude(raw, SIGN_BITS[name])
    return int(raw)
