"""Feetech STS/SCS servos on a half-duplex serial bus: the bus, its port, its errors and the STS3215 control table."""
