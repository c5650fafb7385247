"""The bus floor: what one message costs on this machine, from two processes in ping-pong.

``python -m concord.bench.bus --role pong --endpoint EP`` listens on EP and answers
every ping; ``python -m concord.bench.bus --role ping --endpoint EP`` connects to it and
sends ``--round-trips`` pings one after another.  Both open their session as the
concord processes do (``bus_config``: the peer profile, pumped subscriptions,
express publishers) and print one JSON line: round trips, wall time and the CPU
they spent during the measured window.  ``bus_floor`` runs the pair and
derives the CPU per message, and from it the most ticks/s the CPU allows a
lockstep loop of N agents (``cpu_ceiling``).
"""

from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import threading
import time

from bus_config.defaults import EXIT_BAD_INPUT
from bus_config.node.args import ProcessArgumentParser
from bus_config.node.proc import exit_process
from concord.bench.variants import VARIANTS, Variant

PAYLOAD = bytes(120)  # about the size of a State message
WARMUP = 200


def cpu_seconds() -> float:
    """User plus system CPU of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def children_cpu_seconds() -> float:
    """User plus system CPU of this process's children that have ended and been waited for, so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def messages_per_tick(segments: int) -> float:
    """Message-equivalents per lockstep tick: (puts + deliveries) / 2.

    Puts: N senses and the tip (plant), N states and N commands (agents), the
    term (leader): 3N + 2.  Deliveries: N senses, the tip, 2(N - 1) states, N
    commands, the term: 4N.  A ping-pong round trip is 2 puts and 2 deliveries.
    """
    return (3 * segments + 2 + 4 * segments) / 2.0


def cpu_ceiling(segments: int, cpu_per_message_s: float, cores: int) -> float:
    """Ticks/s when all ``cores`` do nothing but move the messages of a tick."""
    return cores / (messages_per_tick(segments) * cpu_per_message_s)


def _run(role: str, endpoint: str, round_trips: int) -> dict:
    from bus_config.transport.bus import Bus

    listen, connect = ([endpoint], []) if role == "pong" else ([], [endpoint])
    bus = Bus.open("peer", listen=listen, connect=connect, robot="bench", name=f"bench-{role}")
    mine, theirs = ("bench/ping", "bench/pong") if role == "ping" else ("bench/pong", "bench/ping")
    pub = bus.publisher(mine, express=True)
    total = WARMUP + round_trips
    count = [0]
    marks: dict[str, tuple[float, float]] = {}
    done = threading.Event()

    def on_message(_key: str, _payload: bytes) -> None:
        count[0] += 1
        if count[0] == WARMUP:
            marks["start"] = (time.perf_counter(), cpu_seconds())
        if count[0] == total:
            marks["end"] = (time.perf_counter(), cpu_seconds())
            done.set()
        if role == "pong" or count[0] < total:
            pub(PAYLOAD)

    bus.subscribe(theirs, on_message)
    try:
        if role == "ping":
            if not pub.wait_matching(30.0):
                raise RuntimeError("no pong matched within 30 s")
            time.sleep(0.3)  # let the peers' links settle
            pub(PAYLOAD)
        if not done.wait(120.0):
            raise RuntimeError(f"{role}: only {count[0]} of {total} messages in 120 s")
        if role == "pong":
            time.sleep(0.2)  # the last answer is on its way
    finally:
        bus.close()
    (t0, c0), (t1, c1) = marks["start"], marks["end"]
    return {"role": role, "round_trips": round_trips, "seconds": t1 - t0, "cpu_s": c1 - c0}


def bus_floor(round_trips: int = 2000, variant: Variant | None = None) -> dict:
    """Ping-pong between two fresh processes; RTT and CPU per message (both sides together).

    ``variant``: how both processes move their messages (None: the default).
    """
    from bus_config.transport.session import free_port, socket_dir, unix_endpoint

    variant = variant or VARIANTS["default"]
    env = variant.env()
    procs: list[subprocess.Popen] = []
    sockets = None
    try:
        sockets = socket_dir() if variant.link == "unix" else None
        endpoint = unix_endpoint(sockets, "pong") if sockets else f"tcp/127.0.0.1:{free_port()}"
        cmd = [sys.executable, "-m", "concord.bench.bus", "--round-trips", str(round_trips), "--endpoint", endpoint]
        for role in ("pong", "ping"):
            procs.append(subprocess.Popen([*cmd, "--role", role], stdout=subprocess.PIPE, text=True, env=env,
                                          process_group=0))  # a terminal's Ctrl-C reaches this process, which ends them
        outs = [p.communicate(timeout=180)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if sockets is not None:
            shutil.rmtree(sockets, ignore_errors=True)
    if any(p.returncode for p in procs):
        raise RuntimeError(f"the ping-pong processes failed (exit {[p.returncode for p in procs]})")
    pong, ping = (json.loads(out.strip().splitlines()[-1]) for out in outs)
    cpu_per_round_trip = (ping["cpu_s"] + pong["cpu_s"]) / round_trips
    return {
        "variant": variant.name,
        "round_trips": round_trips,
        "rtt_us": ping["seconds"] / round_trips * 1e6,
        "cpu_per_round_trip_us": cpu_per_round_trip * 1e6,
        "cpu_per_message_us": cpu_per_round_trip / 2 * 1e6,
    }


def main(argv: list[str] | None = None) -> int:
    parser = ProcessArgumentParser(prog="python -m concord.bench.bus", description=__doc__.splitlines()[0])
    parser.add_argument("--role", choices=("ping", "pong"), required=True)
    parser.add_argument("--endpoint", required=True,
                        help="tcp/127.0.0.1:PORT or unixsock-stream/PATH (pong listens, ping connects)")
    parser.add_argument("--round-trips", type=int, default=2000)
    args = parser.parse_args(argv)
    if args.round_trips < 1:
        print(f"{parser.prog}: error: --round-trips must be >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        result = _run(args.role, args.endpoint, args.round_trips)
    except (RuntimeError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    exit_process(main())
