"""Benchmarks of the VSTB: each figure measured side by side with its limit in the same run (vstb bench)."""
