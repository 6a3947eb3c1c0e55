"""The Feetech bus's named errors: every communication failure says which port, motor and register failed.

A loose cable must read as "motor 'elbow_flex' (id 3) did not answer", never as a numpy error or a silently
zero position; and after a stop a person must learn whether torque is off or which motors to cut power to
(``torque_report``).
"""

from __future__ import annotations

import termios
from collections.abc import Iterable

from clon.errors import ClonError
from clon.robot.feetech.control_table import (
    ERRBIT_OVERLOAD,
    ERROR_BITS,
    Motor,
)


class BusError(ClonError):
    """Base of every servo-bus failure. ``unconfirmed``: set once the bus itself has tried torque off after
    this error (the motors it could not confirm; ``[]`` = all confirmed); None = no torque-off attempted."""

    unconfirmed: list[str] | None = None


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


class PortLostError(BusError):
    """The serial port failed mid-use (unplugged, I/O error, timeout); ``unconfirmed`` lists the motors whose
    torque-off could not be confirmed afterwards (None: no torque-off attempted yet)."""

    def __init__(self, message: str, unconfirmed: list[str] | None = None) -> None:
        super().__init__(message)
        self.unconfirmed = unconfirmed


class TorqueOffError(BusError):
    """Torque could not be confirmed off on some motors: the arm may still be driven."""


def torque_report(unconfirmed: Iterable[str], motors: dict[str, Motor]) -> str:
    """What a person must know after a stop: torque is confirmed off, or which motors to cut power to."""
    names = list(unconfirmed)
    if not names:
        return "torque off confirmed on all motors"
    ids = ",".join(str(motors[n].id) if n in motors else n for n in names)
    return f"could not confirm torque off on motors {ids} ({', '.join(names)}): CUT THE ARM'S POWER"


def describe_fault(exc: BaseException) -> str:
    """A low-level exception (pyserial, termios, the SDK's parser) as one line for a ``BusError`` message."""
    if isinstance(exc, termios.error) and len(exc.args) == 2:
        return f"termios.error [Errno {exc.args[0]}] {exc.args[1]}"
    return f"{type(exc).__name__}: {exc}"




def check_error_byte(m: Motor, what: str, error: int) -> None:
    """A status packet's error byte as ``MotorHardwareError``; an overload is ``MotorOverloadError``, the one
    that torque off releases (``clon robot recover``)."""
    if not error:
        return
    bits = [label for bit, label in ERROR_BITS if error & bit]
    cls = MotorOverloadError if error & ERRBIT_OVERLOAD else MotorHardwareError
    raise cls(f"motor {m.name!r} (id {m.id}) reports {', '.join(bits) or hex(error)} error ({what})")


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
    "PortLostError",
    "TorqueOffError",
    "torque_report",
    "describe_fault",
    "check_error_byte",
]
