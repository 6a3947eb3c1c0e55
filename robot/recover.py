"""`clon robot recover`: the documented way out of an overload (instead of a power cycle when it works).

1. torque off on every motor (on the STS3215, releasing torque also releases a tripped overload protection);
2. wait (let a hot motor cool, let a person clear what the arm ran into);
3. check that no hardware-error bit is still latched (Status, register 65); a motor that keeps one needs a
   power cycle, and the error says so;
4. the pre-flight check (temperature, voltage, motor calibration), then torque back on at a reduced Torque_Limit,
   holding the current pose (Goal_Position = Present_Position first, so nothing jumps).
"""

from __future__ import annotations

import time
from collections.abc import Callable

from clon.errors import ClonError
from clon.robot.feetech.errors import TorqueOffError, torque_report
from clon.robot.motor_calibration import Calibration
from clon.robot.so101 import RECOVER_TORQUE_LIMIT
from clon.robot.telemetry import error_bits, preflight


class RecoverError(ClonError):
    """A motor kept its hardware error through torque off and the wait: only a power cycle clears it."""


def recover(bus, cal: Calibration, wait_s: float = 5.0, torque_limit: int = RECOVER_TORQUE_LIMIT,
            enable: bool = True, sleep: Callable[[float], None] = time.sleep) -> dict[str, list[str]]:
    """Run the recovery; returns the error bits each motor had before it (``{}`` entries: none)."""
    if isinstance(torque_limit, bool) or not isinstance(torque_limit, int) or not 1 <= torque_limit <= 1000:
        raise RecoverError(f"torque limit {torque_limit!r}: expected 1..1000 (0.1 % of the maximum torque)")
    before = {n: error_bits(v) for n, v in bus.sync_read("Status", check_error_bits=False).items()}
    unconfirmed = bus.torque_off_all()
    if unconfirmed:
        raise TorqueOffError(f"recover: {torque_report(unconfirmed, bus.motors)}")
    sleep(wait_s)
    still = {n: error_bits(v) for n, v in bus.sync_read("Status", check_error_bits=False).items() if v}
    if still:
        desc = "; ".join(f"motor {n!r} (id {bus.motors[n].id}): {','.join(b)}" for n, b in still.items())
        raise RecoverError(
            f"still latched after torque off and {wait_s:g} s: {desc}. Power-cycle the arm (unplug its supply "
            "for a few seconds), then run `clon robot status`"
        )
    if enable:
        preflight(bus, cal)
        for name in bus.motors:
            bus.write("Torque_Limit", name, torque_limit)
        bus.enable_torque()
    return before
