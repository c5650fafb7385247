"""Several hosts without Docker: agents in their own network namespaces, joined to the router by veth links.

The router, the plant and the leader run in the root namespace; the segment
agents run in two namespaces created here ("host A" 10.231.k.2/24, "host B"
10.231.k+1.2/24, each linked to the root namespace by a veth pair whose root end
is .1).  Every process opens the client profile and connects to the router, the
agents through their veth peer address, so every sense, state, cmd and term
message of the control loop crosses a real network stack between "hosts".
Agents claim their index (``--index auto``) and are started alternately in A
and B, so every neighbour pair sits on different hosts.

The lockstep run must still equal ``concord sim`` exactly.  The namespaces,
links and processes are removed (by name and PID) in ``finally``.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from proc_helpers import require_root, require_tool
from spawn import Procs, wait_until

from bus_config.transport.session import free_port
from concord.analysis.metrics import build_summary
from concord.config import make_config
from concord.sim.vectorised import simulate

pytestmark = pytest.mark.slow


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def _free_subnets() -> int:
    """A k such that 10.231.k.0/24 and 10.231.(k+1).0/24 are not in use on this machine."""
    used = ip("-4", "addr").stdout + ip("-4", "route").stdout
    for k in range(1 + (os.getpid() % 120) * 2, 250, 2):
        if f"10.231.{k}." not in used and f"10.231.{k + 1}." not in used:
            return k
    pytest.fail("no free pair of 10.231.x.0/24 subnets on this machine for the test's veth links")


class Hosts:
    """Network namespaces, each linked to the root namespace by a veth pair."""

    def __init__(self) -> None:
        self.namespaces: list[str] = []
        self.links: list[str] = []
        self.addr: dict[str, tuple[str, str]] = {}  # ns -> (root-side address, ns-side address)

    def add(self, name: str, subnet: str) -> None:
        tag = f"{os.getpid() % 100000}{name}"
        ns, root_if, ns_if = f"concord-{tag}", f"cc{tag}r", f"cc{tag}n"
        ip("netns", "add", ns)
        self.namespaces.append(ns)
        ip("link", "add", root_if, "type", "veth", "peer", "name", ns_if)
        self.links.append(root_if)
        ip("link", "set", ns_if, "netns", ns)
        ip("addr", "add", f"{subnet}.1/24", "dev", root_if)
        ip("link", "set", root_if, "up")
        ip("-n", ns, "addr", "add", f"{subnet}.2/24", "dev", ns_if)
        ip("-n", ns, "link", "set", ns_if, "up")
        ip("-n", ns, "link", "set", "lo", "up")
        self.addr[ns] = (f"{subnet}.1", f"{subnet}.2")

    def rx_bytes(self, root_if: str) -> int:
        return int(Path(f"/sys/class/net/{root_if}/statistics/rx_bytes").read_text())

    def remove(self) -> None:
        for ns in self.namespaces:
            ip("netns", "del", ns, check=False)  # takes its veth end, and with it the pair
        for link in self.links:
            ip("link", "del", link, check=False)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """Two namespaces.  Not root: skipped (namespaces need it).  Root: iproute2 must be there and the kernel must
    let it make them, else the test fails and says which (CI must not pass by skipping)."""
    require_root("network namespaces need root")
    require_tool("ip", "the network namespace test makes its hosts with iproute2")
    h = Hosts()
    try:
        k = _free_subnets()
        try:
            h.add("a", f"10.231.{k}")
            h.add("b", f"10.231.{k + 1}")
        except subprocess.CalledProcessError as exc:
            pytest.fail(f"root, but cannot create network namespaces and veth links: {' '.join(exc.cmd)}: "
                        f"{exc.stderr.strip()}")
        yield h
    finally:
        h.remove()




def claimed_slot(procs: Procs, name: str) -> int | None:
    for line in procs.log(name).splitlines():
        if "claimed slot" in line:
            return int(line.split("claimed slot")[1].split()[0])
    return None


def test_agents_on_two_network_namespaces_equal_sim(hosts: Hosts, procs: Procs, tmp_path: Path) -> None:
    cfg = make_config(None, {"segments": 5, "duration": 10.0})
    waypoints = cfg.waypoints()
    ns_a, ns_b = hosts.namespaces
    port = free_port()
    listen = [f"tcp/127.0.0.1:{port}"] + [f"tcp/{hosts.addr[ns][0]}:{port}" for ns in (ns_a, ns_b)]
    procs.module("router", "bus_config.transport.router", "--listen", ",".join(listen))
    assert procs.wait_log("router", "up: zid"), procs.logs()

    local = ["--profile", "client", "--connect", f"tcp/127.0.0.1:{port}"]
    result = tmp_path / "plant_result.json"
    procs.module("plant", "plant", "--segments", str(cfg.segments), "--dt", repr(cfg.dt),
                 "--duration", repr(cfg.duration), "--mode", "lockstep", "--cmd-timeout", "10",
                 "--start-timeout", "300", "--result", str(result), *local)
    procs.module("leader", "tip_leader", "--gain", repr(cfg.gain), "--gamma", repr(cfg.gamma),
                 "--target", *map(repr, cfg.target), *local)

    # Alternate hosts, one claim at a time: slots 1, 3, 5 on A and 2, 4 on B.
    where: dict[int, str] = {}
    for k in range(cfg.segments):
        ns = (ns_a, ns_b)[k % 2]
        name = f"agent{k + 1}"
        router_addr = hosts.addr[ns][0]
        procs.module(name, "segment_agent", "--index", "auto", "--mode", "lockstep", "--profile", "client",
                     "--connect", f"tcp/{router_addr}:{port}", prefix=["ip", "netns", "exec", ns])
        assert wait_until(lambda name=name: claimed_slot(procs, name) is not None, 120), procs.logs()
        where[claimed_slot(procs, name)] = ns  # type: ignore[index]
    assert where == {1: ns_a, 2: ns_b, 3: ns_a, 4: ns_b, 5: ns_a}

    plant = procs.procs["plant"]
    assert wait_until(lambda: plant.poll() is not None, 300), procs.logs()
    assert plant.returncode == 0, procs.logs()
    out = json.loads(result.read_text())
    assert out["status"] == "ok" and out["stale_rounds"] == 0, out
    assert "starting without" not in procs.log("plant")

    # The control loop went through the veth links (root-side rx = what the agents on that host sent).
    for link in hosts.links:
        assert hosts.rx_bytes(link) > 200_000, (link, hosts.rx_bytes(link))
    print(f"lockstep over veth: {out['ticks']} ticks at {out['ticks_per_s']:.0f} ticks/s; "
          f"root-side rx bytes {[hosts.rx_bytes(link) for link in hosts.links]}")

    up = build_summary(
        segments=cfg.segments, gain=cfg.gain, dt=out["dt"], gamma=cfg.gamma,
        tips=np.array(out["tips"], dtype=float), waypoints=waypoints,
        p_final=np.array(out["p"], dtype=float), R_final=np.array(out["R"], dtype=float),
        initial_length=cfg.initial_length, mcap=None,
    )
    sim = simulate(cfg, waypoints).summary()
    assert up["converged"] and sim["converged"]
    assert up["ticks"] == sim["ticks"] == cfg.ticks
    for key in ("final_error", "final_lengths", "final_p_global", "initial_error", "final_tip", "rmse"):
        assert up[key] == sim[key], key
