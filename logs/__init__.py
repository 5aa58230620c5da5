"""MCAP recording of a run and its review."""
