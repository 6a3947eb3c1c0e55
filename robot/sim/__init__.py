"""The simulated SO-101: a serial bus that answers like STS3215 servos, the arm's kinematic and MuJoCo twins, and the simulated pick."""
