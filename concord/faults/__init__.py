"""Fault runs: kill, freeze, delay or restart a process by spec; the fault suite; the delay margin."""
