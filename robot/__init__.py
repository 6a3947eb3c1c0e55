"""clon.robot: SO-101 arm (Feetech STS3215 bus, calibration, kinematics, camera-table calibration, pick)."""
