"""The estimation core: GTSAM backend, session pipeline, map products, exports."""
