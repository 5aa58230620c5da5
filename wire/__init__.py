"""The wire both sides share: the DBC and its codec, bus opening, the private namespace, the IMU link, zenoh config."""
