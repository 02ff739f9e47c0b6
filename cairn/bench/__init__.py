"""Benchmarks, load generation and the simulator they share: ``cairn bench ...``."""
