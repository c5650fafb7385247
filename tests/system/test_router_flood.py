"""Idle connections cannot block logins: 300 TCP connections held open on the secure router, and a valid login
still succeeds at once (they once held it off until their 10 s handshake timeout).  Loopback only, bounded in
count and in time; every process and socket is ended at the end."""

from __future__ import annotations

import socket
import subprocess
import sys
import time
from pathlib import Path

from proc_helpers import wait_port

from bus_config.transport.session import free_port

IDLE = 300
LOGIN_BOUND_S = 5.0  # well under the old 10 s: the login may wait for the CPU on a loaded machine, not for a slot


def test_a_valid_login_succeeds_while_300_idle_connections_are_held(tmp_path: Path, procs) -> None:
    creds = tmp_path / "creds"
    made = subprocess.run([sys.executable, "-m", "concord", "creds", "--segments", "2", "--out", str(creds)],
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    port = free_port()
    procs.module("router", "bus_config.transport.router", "--profile", str(creds / "router.json5"),
                 "--listen", f"tcp/127.0.0.1:{port}")
    wait_port(port)
    idle = []
    try:
        for _ in range(IDLE):
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        t0 = time.monotonic()
        login = subprocess.run(
            [sys.executable, "-c", "import sys\nfrom bus_config.transport.session import open_session\n"
             f"open_session({str(creds / 'operator.json5')!r}, [], ['tcp/127.0.0.1:{port}']).close()\nprint('in')"],
            capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
    finally:
        for s in idle:
            s.close()
    assert len(idle) == IDLE
    assert login.returncode == 0 and login.stdout.strip() == "in", login.stderr[-500:]
    assert took < LOGIN_BOUND_S, took
    # and a wrong password is still refused under the same flood
    bad = (creds / "operator.json5").read_text().replace('"password": "', '"password": "x')
    (tmp_path / "wrong.json5").write_text(bad)
    refused = subprocess.run(
        [sys.executable, "-c", "from bus_config.transport.session import open_session\n"
         f"open_session({str(tmp_path / 'wrong.json5')!r}, [], ['tcp/127.0.0.1:{port}']).close()"],
        capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0
