"""The recorder: every bus message to MCAP, Rerun streaming, replay and figures."""
