"""Serving the planner: the AlpaSim-compatible gRPC driver service (``lapla serve``).

``proto/`` the protocol files and generated stubs, ``session`` the gRPC-free per-session logic,
``server`` the servicer and :func:`~lapla.serve.server.serve`, ``client`` a Python client and a
``lapla serve`` child process.
"""
