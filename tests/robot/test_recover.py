"""`clon robot recover` and `clon robot status` from a cold start, the way an operator meets an overload: the
servo latched it while one process drove the arm, and the commands run later, each in a process of its own.

The simulated arm is `clon robot sim-bus` in its own process (its motors' state outlives the processes that
open its port, as a real arm's does); every other step is a separate `python -m clon` process.
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time

import pytest

from clon.robot.so101 import MOTOR_NAMES

PY = [sys.executable, "-m", "clon", "robot"]
TIMEOUT_S = 60

# One process that drives elbow_flex into the latched trip (the simulated servo trips at its 2nd goal write),
# then dies without a torque off (killed, a crash, the PC's power), so the protection stays latched.
DRIVE_AND_DIE = """
import os, signal, sys
from clon.errors import ClonError
from clon.robot.feetech.bus import FeetechBus
from clon.robot.motor_calibration import load_calibration
cal = load_calibration(sys.argv[2])
bus = FeetechBus(sys.argv[1], calibration=cal, min_timeout_ms=100)
bus.connect()
bus.enable_torque(["elbow_flex"])
try:
    bus.write("Goal_Position", "elbow_flex", 2100)
except ClonError as exc:
    print(f"tripped: {exc}", flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


class SimArm:
    """`clon robot sim-bus --calibrated` running in its own process."""

    def __init__(self, tmp_path, faults: list[str]) -> None:
        self.cal = tmp_path / "so101.json"
        cmd = PY + ["sim-bus", "--calibrated", "--calibration-out", str(self.cal)]
        for f in faults:
            cmd += ["--fault", f]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.port = self._wait_for_port()

    def _wait_for_port(self) -> str:
        """The port from the sim-bus's output, read by a thread (select() on a buffered pipe misses a line that
        arrived in the same chunk as the one before it: the port line after "nominal calibration: ...")."""
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: [lines.put(ln) for ln in self.proc.stdout], daemon=True).start()
        deadline, seen = time.monotonic() + TIMEOUT_S, []
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=0.5)
            except queue.Empty:
                if self.proc.poll() is not None and lines.empty():
                    break
                continue
            seen.append(line)
            if " on: " in line:
                return line.rsplit(" on: ", 1)[1].strip()
        self.stop()
        raise AssertionError(f"sim-bus printed no port: {''.join(seen)!r}")

    def run(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(PY + list(args), capture_output=True, text=True, timeout=TIMEOUT_S)

    def status(self) -> tuple[int, dict]:
        done = self.run("status", "--port", self.port, "--calibration", str(self.cal), "--json")
        assert "Traceback" not in done.stderr, done.stderr
        assert done.stdout.strip(), done.stderr
        return done.returncode, json.loads(done.stdout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # sim-bus stops on Ctrl-C
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()


@pytest.fixture
def arm(tmp_path):
    arms = []

    def start(*faults: str) -> SimArm:
        arms.append(SimArm(tmp_path, list(faults)))
        return arms[-1]

    yield start
    for a in arms:
        a.stop()


def test_overload_latched_by_one_process_is_cleared_by_recover_in_a_new_one(arm):
    a = arm("3:tripped@2")
    driver = subprocess.run([sys.executable, "-c", DRIVE_AND_DIE, a.port, str(a.cal)],
                            capture_output=True, text=True, timeout=TIMEOUT_S)
    assert driver.returncode == -signal.SIGKILL and "tripped: motor 'elbow_flex' (id 3) reports overload" in driver.stdout

    rc, before = a.status()  # a new process: shows the fault instead of dying on it
    assert rc == 1
    assert before["motors"]["elbow_flex"]["errors"] == ["overload"]
    assert before["motors"]["elbow_flex"]["torque"] is False  # the protection unloaded the motor
    assert all(before["motors"][n]["errors"] == [] for n in MOTOR_NAMES if n != "elbow_flex")
    assert before["preflight"] == ["motor 'elbow_flex' (id 3): latched hardware error overload; run `clon robot recover`"]

    fixed = a.run("recover", "--port", a.port, "--calibration", str(a.cal), "--wait", "0")
    assert fixed.returncode == 0, fixed.stderr
    lines = fixed.stdout.splitlines()
    assert "elbow_flex     before: overload  now: clear" in lines
    assert "shoulder_pan   before: no error  now: clear" in lines
    assert lines[-1] == "errors cleared; torque on at 50 % holding the current pose"

    rc, after = a.status()  # another new process: the clean state
    assert rc == 0 and after["preflight"] == []
    assert all(t["errors"] == [] and t["torque"] for t in after["motors"].values())


def test_fault_latched_before_any_process_connected_is_shown_and_cleared(arm):
    a = arm("2:tripped", "6:tripped")  # the arm was already latched when it was switched over to this PC
    refused = a.run("calibrate", "--port", a.port, "--out", str(a.cal) + ".new")  # a command that needs a clean arm
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert refused.stderr.startswith("clon: error: motor 'shoulder_lift' (id 2) reports overload error (ping); "
                                     f"`clon robot status --port {a.port}` shows")
    assert "`clon robot recover` releases an overload" in refused.stderr  # the way out is named
    rc, before = a.status()
    assert rc == 1 and [n for n, t in before["motors"].items() if t["errors"]] == ["shoulder_lift", "gripper"]
    plain = a.run("status", "--port", a.port)  # the table, too, shows the fault rather than dying on it
    assert plain.returncode == 1 and plain.stderr == ""
    assert "gripper" in plain.stdout and "overload" in plain.stdout and "pre-flight: REFUSED" in plain.stdout
    fixed = a.run("recover", "--port", a.port, "--calibration", str(a.cal), "--wait", "0", "--no-enable")
    assert fixed.returncode == 0, fixed.stderr
    assert "shoulder_lift  before: overload  now: clear" in fixed.stdout.splitlines()
    assert fixed.stdout.splitlines()[-1] == "errors cleared; torque is off"
    rc, after = a.status()
    assert rc == 0 and all(t["errors"] == [] and not t["torque"] for t in after["motors"].values())


def test_error_that_outlives_torque_off_is_a_one_line_power_cycle_error_and_stays_shown(arm):
    a = arm("6:overload")  # latched until a power cycle: torque off does not release it
    rc, before = a.status()
    assert rc == 1 and before["motors"]["gripper"]["errors"] == ["overload"]
    failed = a.run("recover", "--port", a.port, "--calibration", str(a.cal), "--wait", "0")
    assert failed.returncode == 2 and failed.stdout == ""
    assert failed.stderr.count("\n") == 1 and "Traceback" not in failed.stderr
    assert failed.stderr.startswith("clon: error: still latched after torque off and 0 s: motor 'gripper' (id 6): "
                                    "overload. Power-cycle the arm")
    rc, after = a.status()
    assert rc == 1 and after["motors"]["gripper"]["errors"] == ["overload"]
    assert not any(t["torque"] for t in after["motors"].values())  # recover left every motor off


def test_status_and_recover_connect_in_process_with_a_latched_error(sim, tmp_path, capsys):
    """The same path without subprocesses (fast, and under coverage): a bus connected after the trip."""
    from clon.cli import main
    from clon.robot.motor_calibration import default_calibration

    cal_path = default_calibration().save(tmp_path / "cal.json")
    bus = sim.calibrated_bus(default_calibration())
    bus.disconnect()
    sim.inject(4, "tripped")
    assert main(["robot", "status", "--port", sim.port, "--json"]) == 1
    shown = json.loads(capsys.readouterr().out)
    assert shown["motors"]["wrist_flex"]["errors"] == ["overload"]
    assert main(["robot", "recover", "--port", sim.port, "--calibration", str(cal_path), "--wait", "0"]) == 0
    assert "wrist_flex     before: overload  now: clear" in capsys.readouterr().out.splitlines()
    assert sim.register(4, "Status") == 0 and sim.register(4, "Torque_Enable") == 1
