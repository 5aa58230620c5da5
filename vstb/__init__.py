"""The `vstb` command line."""
