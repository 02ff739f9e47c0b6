"""Cairn: a factor-graph 2D laser SLAM backend served over HTTP.

Its rooms: ``cairn.server`` (HTTP only), ``cairn.graph`` (the estimation core),
``cairn.frontends`` (measurement models and compiled kernels), ``cairn.clients`` (the
HTTP client, log readers, replay and the ``cairn`` command) and ``cairn.bench``
(benchmarks, load generation and the simulator they share). Importing ``cairn`` or
``cairn.clients.client`` loads neither GTSAM nor the web framework.
"""
__version__ = "0.1.0"
