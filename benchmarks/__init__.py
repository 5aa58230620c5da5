"""Benchmarks of the VSTB: every figure measured side by side with its limit in the same run (`vstb bench`)."""
