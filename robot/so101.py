"""The SO-101 follower arm's configuration: its six motors (ids, LeRobot names, STS3215 model) and the
register values LeRobot writes to them.

The servo itself (the STS3215 control table, register encodings) is in ``control_table``; this module
only says which servos make up the SO-101 and how LeRobot configures them, as in LeRobot's
``lerobot/robots/so101_follower/so101_follower.py``.
"""

from __future__ import annotations

from clon.robot.feetech.control_table import Motor

# The SO-101 follower arm as LeRobot names it (ids 1..6).
SO101_MOTORS: tuple[Motor, ...] = (
    Motor(1, "shoulder_pan"),
    Motor(2, "shoulder_lift"),
    Motor(3, "elbow_flex"),
    Motor(4, "wrist_flex"),
    Motor(5, "wrist_roll"),
    Motor(6, "gripper"),
)
MOTOR_NAMES: tuple[str, ...] = tuple(m.name for m in SO101_MOTORS)
ARM_JOINTS: tuple[str, ...] = MOTOR_NAMES[:5]

# LeRobot's SO-101 follower configuration (``SO101Follower.configure``): fast response, full acceleration,
# softer P gain to avoid shaking, and a gripper held at half torque/current to avoid burning it out.
LEROBOT_BUS_CONFIG: dict[str, int] = {
    "Return_Delay_Time": 0,
    "Maximum_Acceleration": 254,
    "Acceleration": 254,
    "Operating_Mode": 0,  # position servo
    "P_Coefficient": 16,
    "I_Coefficient": 0,
    "D_Coefficient": 32,
}
LEROBOT_GRIPPER_CONFIG: dict[str, int] = {
    "Max_Torque_Limit": 500,
    "Protection_Current": 250,
    "Overload_Torque": 25,
}

# Pre-flight limits. The follower's STS3215 (12 V, 1/345) run from the 12 V supply of LeRobot's SO-101 bill of
# materials; below ~10 V (a 5 V / 7.4 V leader supply on the follower, a sagging adapter) they lose torque and
# brown out mid-motion, above 13.5 V the supply is not the 12 V one. The STS3215's own protection is in its
# registers (factory Max_Temperature_Limit 70 deg C, Min/Max_Voltage_Limit): pre-flight also refuses outside
# those, and leaves ``TEMPERATURE_MARGIN_C`` below the temperature limit so the servo does not unload mid-pick.
SUPPLY_VOLTAGE_RANGE_V: tuple[float, float] = (10.0, 13.5)
TEMPERATURE_MARGIN_C = 5

# Overload handling. The STS3215 trips its own protection past Overload_Torque (factory 80 %, LeRobot sets the
# gripper's to 25 %) for Protection_Time; the pick stops first, when a joint's Present_Load passes these
# (% of the maximum torque), so the servo never latches mid-motion. The gripper closes with Torque_Limit
# ``GRIPPER_GRASP_TORQUE_LIMIT`` (0.1 % units, register 48): squeezing a rigid object then saturates at 20 %,
# below its 24 % stop and LeRobot's 25 % trip, so a firm grasp is not an overload.
ARM_OVERLOAD_PCT = 70.0
GRIPPER_OVERLOAD_PCT = 24.0
GRIPPER_GRASP_TORQUE_LIMIT = 200
# `clon robot recover`: torque comes back at this Torque_Limit (0.1 %) so a joint that is still against
# something pushes gently; LeRobot's gripper Max_Torque_Limit is 500 for the same reason.
RECOVER_TORQUE_LIMIT = 500
