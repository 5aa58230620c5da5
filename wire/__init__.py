"""The wire both sides share: the DBC and its codec, bus opening, the private namespace,
the MAVLink IMU link and the zenoh config."""
