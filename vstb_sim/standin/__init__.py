"""Stand-ins, not product code: a scripted VSTB for the gateway and a scripted gateway for the emulator.

Tests and the benchmarks (benchmarks/) use them; no product module imports this package.
"""
