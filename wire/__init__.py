"""The wire both sides share: the DBC and its codec, bus opening, the private namespace,
the MAVLink IMU link, the zenoh config, and thread priority (bookkeeping yields to the tick)."""
