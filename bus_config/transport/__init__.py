"""Transports: zenoh sessions and profiles, the Bus wrapper, the router, the secure bus, slot claims."""
