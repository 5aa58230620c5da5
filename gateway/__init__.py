"""The gateway process: CAN and MAVLink to the testbed, zenoh to the ground, the mobility model in between."""
