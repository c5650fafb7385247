"""``concord up``: the processes of one distributed run, started, watched and stopped by PID."""
