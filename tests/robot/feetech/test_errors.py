"""The bus's error texts on their own: what a person reads after a stop, and what an error byte means."""

import termios

import pytest

from clon.robot.feetech.control_table import ERRBIT_OVERHEAT, ERRBIT_OVERLOAD, ERRBIT_VOLTAGE, Motor
from clon.robot.feetech.errors import (
    MotorHardwareError,
    MotorOverloadError,
    check_error_byte,
    describe_fault,
    torque_report,
)
from clon.robot.so101 import SO101_MOTORS

MOTORS = {m.name: m for m in SO101_MOTORS}


def test_torque_report_names_the_motors_to_cut_power_to():
    assert torque_report([], MOTORS) == "torque off confirmed on all motors"
    msg = torque_report(["elbow_flex", "gripper"], MOTORS)
    assert msg == "could not confirm torque off on motors 3,6 (elbow_flex, gripper): CUT THE ARM'S POWER"


def test_an_overload_bit_is_the_overload_error_other_bits_a_hardware_error():
    m = Motor(4, "wrist_flex")
    check_error_byte(m, "ping", 0)  # no bit set: nothing raised
    with pytest.raises(MotorOverloadError, match=r"'wrist_flex' \(id 4\) reports overload, overheat error \(read x\)"):
        check_error_byte(m, "read x", ERRBIT_OVERLOAD | ERRBIT_OVERHEAT)
    with pytest.raises(MotorHardwareError, match="reports input voltage error") as info:
        check_error_byte(m, "ping", ERRBIT_VOLTAGE)
    assert not isinstance(info.value, MotorOverloadError)
    with pytest.raises(MotorHardwareError, match="reports 0x40 error"):  # a bit the datasheet leaves unnamed
        check_error_byte(m, "ping", 0x40)


def test_describe_fault_reads_termios_errors_like_oserrors():
    assert describe_fault(termios.error(5, "Input/output error")) == "termios.error [Errno 5] Input/output error"
    assert describe_fault(ValueError("closed")) == "ValueError: closed"
