"""Measurement -> constraint: pure numpy/scipy frontends (no GTSAM, no HTTP)."""
