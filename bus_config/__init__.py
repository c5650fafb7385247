"""concord bus configuration: wire schema, key expressions, zenoh profiles, the Bus wrapper.

Modules (import what you need; importing this package imports nothing else):

* :mod:`bus_config.schema`   message classes by kind, FileDescriptorSet for MCAP
* :mod:`bus_config.keys`     key expressions ``concord/<robot>/...``
* :mod:`bus_config.codec`    encoders, validating ``decode``, TickGuard, RejectCounter
* :mod:`bus_config.session`  ``open_session`` and the command-line bus arguments
* :mod:`bus_config.bus`      ``Bus``, the per-process wrapper of one zenoh session
* :mod:`bus_config.claim`    slot claiming for ``--index auto`` agents (plant and agent ends)
* :mod:`bus_config.router`   ``python -m bus_config.router``: a router process (compose, several hosts)
* :mod:`bus_config.gen`      ``python -m bus_config.gen [--check]`` regenerates concord_pb2
"""
