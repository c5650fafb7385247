"""concord's bus: what every process shares, in three layers (importing this package imports nothing).

* :mod:`bus_config.wire`       key expressions, the protobuf schema (``concord.proto``), the validating codec
* :mod:`bus_config.transport`  zenoh sessions and profiles, ``Bus``, the router, the secure bus, slot claims
* :mod:`bus_config.node`       the node runtime: flags, logging, files, guards, process plumbing
"""
