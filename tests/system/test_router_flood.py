"""Idle connections cannot block logins: 300 TCP connections held open on the secure router, and a valid login
still succeeds (they once held it off until their handshake timeout, when zenoh let only 100 handshakes wait at
once).  The router of the test waits 10 minutes for a handshake instead of its 2 s, so a login held off by the
idle connections could not come in within the login's 60 s: no time is measured.  Loopback only, bounded in
count; every process and socket is ended at the end."""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

from proc_helpers import wait_port

from bus_config.transport.secure import ACCEPT
from bus_config.transport.session import free_port

IDLE = 300
SHIPPED = f'"accept_timeout": {ACCEPT["accept_timeout"]}'  # the secure router's handshake timeout, ms
PATIENT = '"accept_timeout": 600000'  # the test's: far beyond the login's 60 s


def test_a_valid_login_succeeds_while_300_idle_connections_are_held(tmp_path: Path, procs) -> None:
    creds = tmp_path / "creds"
    made = subprocess.run([sys.executable, "-m", "concord", "creds", "--segments", "2", "--out", str(creds)],
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    profile = (creds / "router.json5").read_text()
    assert profile.count(SHIPPED) == 1
    (creds / "router.json5").write_text(profile.replace(SHIPPED, PATIENT))
    port = free_port()
    procs.module("router", "bus_config.transport.router", "--profile", str(creds / "router.json5"),
                 "--listen", f"tcp/127.0.0.1:{port}")
    wait_port(port)
    idle = []
    try:
        for _ in range(IDLE):
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        login = subprocess.run(
            [sys.executable, "-c", "import sys\nfrom bus_config.transport.session import open_session\n"
             f"open_session({str(creds / 'operator.json5')!r}, [], ['tcp/127.0.0.1:{port}']).close()\nprint('in')"],
            capture_output=True, text=True, timeout=60)
    finally:
        for s in idle:
            s.close()
    assert len(idle) == IDLE
    assert login.returncode == 0 and login.stdout.strip() == "in", login.stderr[-500:]
    # and a wrong password is still refused under the same flood
    bad = (creds / "operator.json5").read_text().replace('"password": "', '"password": "x')
    (tmp_path / "wrong.json5").write_text(bad)
    refused = subprocess.run(
        [sys.executable, "-c", "from bus_config.transport.session import open_session\n"
         f"open_session({str(tmp_path / 'wrong.json5')!r}, [], ['tcp/127.0.0.1:{port}']).close()"],
        capture_output=True, text=True, timeout=60)
    assert refused.returncode != 0
