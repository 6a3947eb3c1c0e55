"""clon.robot: SO-101 arm (Feetech STS3215 bus, calibration, kinematics, camera-table calibration, pick).

Modules, after LeRobot's ``motors/`` layout (vendor data apart from the bus, the arm apart from the servo):

- ``control_table``: the STS3215 control table and register encodings, as data
- ``so101``: the SO-101 arm: motor ids/names, LeRobot's register configuration
- ``bus``: ``FeetechBus`` on ``scservo_sdk`` and its ``BusError`` family
- ``calibration``: LeRobot's calibration file, ticks <-> angles, the calibration procedure
- ``kinematics``: forward/inverse kinematics from ``so101_new_calib.urdf``
- ``camera``: one frame from the top-down camera (or an image file)
- ``table_calibration``: camera -> table homography (ArUco) and the base-to-table transform
- ``pick``: plan and execute a top-down pick-and-place (library)
- ``run_pick``: the ``clon robot pick`` pipeline (frame -> detection -> plan -> dry run or execute)
- ``sim_bus``, ``sim_arm``, ``sim_scene``: simulated bus (pty), MuJoCo arm, synthetic camera frame
- ``sim_physics``, ``sim_mujoco_scene``, ``sim_pick``: a bus whose motors are MuJoCo joints, the MuJoCo table
  scene (ArUco board, object, overhead RGB-D camera), and the closed-loop simulated pick of ``pick --sim``
- ``cli``: the ``clon robot`` subcommands

The public names below are re-exported lazily (module ``__getattr__``), so ``import clon.robot`` (done by
the ``clon`` CLI on start-up) stays standard-library only; ``from clon.robot import FeetechBus, BusError``
imports ``clon.robot.feetech.bus`` (numpy, pyserial, scservo_sdk) at that point.
"""

from __future__ import annotations

import importlib

_EXPORTS: dict[str, tuple[str, ...]] = {
    "feetech.bus": (
        "FeetechBus",
        "BusError",
        "PortNotFoundError",
        "PortBusyError",
        "BaudrateError",
        "MotorNotRespondingError",
        "ChecksumError",
        "MotorHardwareError",
        "MotorOverloadError",
        "MotorMismatchError",
        "PortLostError",
        "TorqueOffError",
    ),
    "motor_calibration": (
        "Calibration",
        "MotorCalibration",
        "CalibrationError",
        "CalibrationMismatchError",
        "JointLimitError",
        "CalibrationRangeError",
        "parse_calibration",
        "load_calibration",
        "default_calibration",
        "write_to_bus",
        "check_against_bus",
        "run_calibration",
    ),
    "feetech.control_table": ("Motor", "RegisterValueError"),
    "so101": ("SO101_MOTORS", "MOTOR_NAMES", "ARM_JOINTS"),
    "kinematics": ("fk", "solve_ik", "UnreachableError"),
    "camera": ("capture_frame", "CameraError"),
    "table_calibration": (
        "MarkerLayout",
        "DEFAULT_LAYOUT",
        "TableCalibration",
        "BaseToTable",
        "calibrate_table",
        "TableCalibrationError",
    ),
    "pick": (
        "PickConfig",
        "PickConfigError",
        "PickPlan",
        "locate_target",
        "plan_pick",
        "interpolate",
        "goals_for",
        "execute",
        "MotionInterrupted",
        "NoDetectionError",
        "MotionError",
        "StepCapError",
    ),
    # run_pick(args) is the CLI handler and shares its module's name, so only the detector factory is here.
    "run_pick": ("detection_source",),
    "sim.bus": ("SimBus",),
}
_MODULE_OF: dict[str, str] = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
