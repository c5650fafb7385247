"""concord: decentralized consensus control of multi-segment soft continuum robots."""

__version__ = "0.1.0"
