"""Runs in one process: the vectorised simulation, the centralized baseline, every core on the loopback bus."""
