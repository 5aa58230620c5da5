"""The VSTB emulator: a rover plant (pybullet or kinematic) behind controller nodes on the CAN bus."""
