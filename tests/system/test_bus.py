"""The Bus over real zenoh on loopback (bus_config/transport/bus.py, session.py), process plumbing
(bus_config/node/proc.py) and the delay fault in a real process (bus_config/transport/delay.py).

Waits are upper bounds for something that must happen (generous: they hold on a loaded 2-core machine);
what must not happen is checked after it would have, with no bound on how fast anything is.
"""

from __future__ import annotations

import argparse
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fuzzing import valid
from spawn import Procs, wait_until

from bus_config.transport.bus import DELIVERIES, Bus
from bus_config.transport.session import (
    BusUnavailableError,
    add_bus_arguments,
    free_port,
    open_session,
    session_from_args,
)
from bus_config.wire import codec
from bus_config.wire.keys import Keys

ROOT = Path(__file__).resolve().parents[2]
K = Keys("arm")
WAIT = 30.0  # s: an upper bound for what must happen


@pytest.fixture
def closer() -> Iterator[list]:
    """Objects (Bus or zenoh.Session) closed at teardown, newest first."""
    opened: list = []
    yield opened
    for obj in reversed(opened):
        obj.close()


@pytest.fixture
def plant(closer: list) -> tuple[Bus, str]:
    """A peer that listens on a free loopback port (the plant's role)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(open_session("peer", listen=[endpoint], connect=[]), name="plant")
    closer.append(bus)
    return bus, endpoint


def peer(closer: list, endpoint: str, name: str) -> Bus:
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name=name)
    closer.append(bus)
    return bus


# ======================================================================= sessions


def test_a_session_zenoh_cannot_open_is_one_line(plant: tuple[Bus, str]) -> None:
    _, endpoint = plant
    with pytest.raises(BusUnavailableError) as info:
        open_session("peer", listen=[endpoint], connect=[])  # the port is the plant's
    message = str(info.value)
    assert message.startswith("cannot open the bus (") and "\n" not in message and ".rs:" not in message


def test_session_from_args_opens_a_peer_pair(closer: list) -> None:
    port = free_port()
    parser = add_bus_arguments(argparse.ArgumentParser())
    a = parser.parse_args(["--profile", "peer", "--listen", f"tcp/127.0.0.1:{port}", "--robot", "r1"])
    b = parser.parse_args(["--profile", "peer", "--connect", f"tcp/127.0.0.1:{port}", "--robot", "r1"])
    sa = session_from_args(a)
    closer.append(sa)
    sb = session_from_args(b)
    closer.append(sb)
    assert wait_until(lambda: list(sb.info.peers_zid()), WAIT)
    assert str(sa.zid()) in [str(z) for z in sb.info.peers_zid()]


def test_router_with_two_clients(closer: list) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_session("router", listen=[endpoint], connect=[])
    closer.append(router)
    a = Bus(open_session("client", listen=[], connect=[endpoint]), name="a")
    closer.append(a)
    b = Bus(open_session("client", listen=[], connect=[endpoint]), name="b")
    closer.append(b)
    got: list[bytes] = []
    b.subscribe(K.tip(), lambda k, p: got.append(p))
    pub = a.publisher(K.tip())
    assert pub.wait_matching(WAIT)
    raw = codec.encode_tip(3, 0, 0.1, [0, 0, 30], np.eye(3), 3)
    pub(raw)
    assert wait_until(lambda: got == [raw], WAIT)
    # the clients talk only to the router
    assert [str(z) for z in a.session.info.routers_zid()] == [str(router.zid())]
    assert list(a.session.info.peers_zid()) == []


def test_start_order_does_not_matter(closer: list) -> None:
    """A peer started before the plant, and a client started before its router, both get through.

    The client's wait is made observable: a plain TCP listener stands on the router's port until the client
    has tried to connect to it (and is left waiting: the stand-in speaks no zenoh), and only then, with the
    client still inside its open, is the router started there."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    early = Bus(open_session("peer", listen=[], connect=[endpoint]), name="early")
    closer.append(early)
    late_plant = Bus(open_session("peer", listen=[endpoint], connect=[]), name="plant")
    closer.append(late_plant)
    assert wait_until(lambda: list(early.session.info.peers_zid()), WAIT)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    opened: list = []
    failed: list[BaseException] = []

    def open_client() -> None:
        try:
            opened.append(open_session("client", listen=[], connect=[endpoint]))  # waits for the router
        except BaseException as exc:
            failed.append(exc)

    with socket.socket() as stand_in:
        stand_in.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        stand_in.bind(("127.0.0.1", port))
        stand_in.listen()
        stand_in.settimeout(WAIT)
        client = threading.Thread(target=open_client)
        client.start()
        try:
            conn, _ = stand_in.accept()  # the client is trying to reach its router: the precondition, seen
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # reset: no TIME_WAIT
            conn.close()
        except BaseException:
            client.join(WAIT)
            raise
    try:
        assert client.is_alive() and not opened and not failed, (opened, failed)  # it is still waiting
        router = open_session("router", listen=[endpoint], connect=[])
        closer.append(router)
    finally:
        client.join(WAIT)
        closer.extend(opened)
    assert not failed and opened, failed
    assert wait_until(lambda: [str(z) for z in opened[0].info.routers_zid()] == [str(router.zid())], WAIT)


# ======================================================================= the Bus


def test_two_peers_exchange_through_the_plant_s_endpoint(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    a = peer(closer, endpoint, "seg1")
    b = peer(closer, endpoint, "seg2")
    got: list[tuple[str, int]] = []
    b.subscribe(K.seg_all("state"), lambda k, p: got.append((k, codec.decode_key(k, p)[2].tick)))
    b.subscribe(K.term(), lambda k, p: None)
    assert b.declared_subscriptions == ["concord/arm/seg/*/state", "concord/arm/leader/term"]
    pub = a.publisher(K.state(1))
    assert a.declared_publishers == ["concord/arm/seg/1/state"]
    assert pub.wait_matching(WAIT), "gossip never connected the two peers"
    pub(codec.encode_state(1, 0, 1, [0, 0, 1], np.eye(3)))
    a.put(K.state(1), codec.encode_state(2, 0, 1, [0, 0, 1], np.eye(3)))
    assert wait_until(lambda: len(got) == 2, WAIT)
    assert got == [("concord/arm/seg/1/state", 1), ("concord/arm/seg/1/state", 2)]


def test_a_subscription_that_keeps_one_hands_a_callback_fallen_behind_the_newest(plant: tuple[Bus, str],
                                                                                 closer: list) -> None:
    """A pumped subscription with ``keep=1``: while the callback is busy with the first of 50, the other 49
    arrive, and it gets the newest next, not a backlog, the 48 between counted as superseded; a plain one
    gets all 50, in order.  Nothing else comes: a sentinel published after them is the next and last."""
    _, endpoint = plant
    a = peer(closer, endpoint, "seg1")
    b = peer(closer, endpoint, "seg2")
    busy = threading.Event()
    latest: list[bytes] = []
    every: list[bytes] = []

    def slow(_key: str, payload: bytes) -> None:
        latest.append(payload)
        if len(latest) == 1:
            busy.wait(WAIT)  # held until every sample is sent

    b.subscribe("t/latest", slow, delivery="thread", keep=1)
    b.subscribe("t/every", lambda _k, p: every.append(p), delivery="thread")
    pubs = {key: a.publisher(key) for key in ("t/latest", "t/every")}
    assert all(pub.wait_matching(WAIT) for pub in pubs.values())
    pubs["t/latest"](b"0")
    assert wait_until(lambda: len(latest) == 1, WAIT)
    for n in range(1, 50):
        pubs["t/latest"](str(n).encode())
        pubs["t/every"](str(n).encode())
    pubs["t/every"](b"end")
    assert wait_until(lambda: len(every) == 50, WAIT)  # every sample has reached b by now
    busy.set()
    assert wait_until(lambda: len(latest) == 2, WAIT)
    # a barrier: a sentinel after them on the same key comes in order, behind anything else still due, and
    # alone (a sample still waiting with it would be superseded and counted)
    pubs["t/latest"](b"end")
    assert wait_until(lambda: latest[-1:] == [b"end"], WAIT), latest
    assert latest == [b"0", b"49", b"end"] and b.superseded == 48, (latest, b.superseded)
    assert every == [str(n).encode() for n in range(1, 50)] + [b"end"]


@pytest.mark.parametrize("delivery", DELIVERIES)
def test_callback_errors_are_caught_and_counted(plant: tuple[Bus, str], closer: list, delivery: str) -> None:
    _, endpoint = plant
    a = peer(closer, endpoint, "a")
    b = peer(closer, endpoint, "b")
    good: list[bytes] = []

    def explode(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    b.subscribe(K.event(), explode, delivery=delivery)
    b.subscribe(K.event(), lambda k, p: good.append(p), delivery=delivery)
    pub = a.publisher(K.event())
    assert pub.wait_matching(WAIT)
    for i in range(3):
        pub(codec.encode_event("x", "a", tick=i))
    assert wait_until(lambda: len(good) == 3 and b.callback_errors.total == 3, WAIT)
    assert b.callback_errors.by_reason == {"callback concord/arm/event": 3}
    assert [codec.decode("event", p).tick for p in good] == [0, 1, 2]


def test_a_callback_failing_in_the_shutdown_is_counted_not_logged(plant: tuple[Bus, str], closer: list) -> None:
    """A callback still running when undeclare begins publishes on an undeclared publisher: shutdown noise."""
    _, endpoint = plant
    a = peer(closer, endpoint, "a")
    b = peer(closer, endpoint, "b")
    entered, release, done = threading.Event(), threading.Event(), threading.Event()
    out = b.publisher(K.tip())

    def on_event(_key: str, _payload: bytes) -> None:
        entered.set()
        release.wait(WAIT)
        try:
            out(b"late")  # undeclared by now: zenoh raises
        finally:
            done.set()

    b.subscribe(K.event(), on_event)
    pub = a.publisher(K.event())
    assert pub.wait_matching(WAIT)
    pub(codec.encode_event("x", "a"))
    assert entered.wait(WAIT)
    b.undeclare()
    release.set()
    assert done.wait(WAIT)
    assert wait_until(lambda: b.shutdown_callback_errors == 1, WAIT)
    assert b.callback_errors.total == 0


def test_query_and_queryable(plant: tuple[Bus, str], closer: list) -> None:
    bus, endpoint = plant
    client = peer(closer, endpoint, "claimer")
    bus.queryable("concord/arm/claim/*", lambda k, p: b"granted:" + (p or b""))
    bus.queryable("concord/arm/other", lambda k, p: None)  # no reply
    assert bus.declared_queryables == ["concord/arm/claim/*", "concord/arm/other"]
    replies: list[tuple[str, bytes]] = []
    assert wait_until(lambda: replies.extend(client.get("concord/arm/claim/3", b"seg3", timeout=1.0)) or replies,
                      WAIT)
    assert replies[0] == ("concord/arm/claim/3", b"granted:seg3")  # a wildcard queryable replies on the query's key
    assert client.get("concord/arm/other", None, timeout=1.0) == []


def test_liveliness_token_put_and_delete_on_close(plant: tuple[Bus, str], closer: list) -> None:
    _, endpoint = plant
    watcher = peer(closer, endpoint, "watcher")
    owner = Bus(open_session("peer", listen=[], connect=[endpoint]), name="seg4")
    closer.append(owner)
    owner.declare_token(K.alive(4))
    changes: list[tuple[str, bool]] = []
    watcher.watch_liveliness(K.seg_all("alive"), lambda k, alive: changes.append((k, alive)))
    assert watcher.declared_liveliness_watches == ["concord/arm/seg/*/alive"]
    assert wait_until(lambda: ("concord/arm/seg/4/alive", True) in changes, WAIT)  # history: an existing token
    owner.close()
    assert wait_until(lambda: ("concord/arm/seg/4/alive", False) in changes, WAIT)


CHILD = textwrap.dedent(
    """
    import sys, time
    from bus_config.wire import codec
    from bus_config.wire.keys import Keys
    from bus_config.transport.bus import Bus
    k = Keys("arm")
    bus = Bus.open("peer", listen=[], connect=[sys.argv[1]], name="child")
    bus.declare_token(k.alive(7))
    pub = bus.publisher(k.event())
    if not pub.wait_matching(60.0):
        sys.exit(3)
    pub(codec.encode_event("join", "seg7", segment=7))
    print("ready", flush=True)
    time.sleep(600)
    """
)


def test_a_process_s_message_arrives_and_its_token_vanishes_when_it_is_killed(
        plant: tuple[Bus, str], closer: list, procs: Procs) -> None:
    """A (a child process) and B (this process) both only connect to the plant's endpoint."""
    _, endpoint = plant
    b = peer(closer, endpoint, "observer")
    events: list = []
    changes: list[tuple[str, bool]] = []
    b.subscribe(K.event(), lambda k, p: events.append(codec.decode("event", p, max_index=8)))
    b.watch_liveliness(K.seg_all("alive"), lambda k, alive: changes.append((k, alive)))
    procs.start("child", ["-c", CHILD, endpoint])
    assert wait_until(lambda: events and ("concord/arm/seg/7/alive", True) in changes, 60.0), procs.logs()
    assert (events[0].kind, events[0].source, events[0].segment) == ("join", "seg7", 7)
    procs.kill("child")  # SIGKILL, by its PID
    assert wait_until(lambda: ("concord/arm/seg/7/alive", False) in changes, WAIT)


THREADS = textwrap.dedent(
    """
    import os, sys, time
    from bus_config.transport.bus import Bus
    bus = Bus.open("peer", listen=[], connect=[sys.argv[1]], name="threads")
    got = []
    bus.subscribe("concord/arm/threads", lambda k, p: got.append(p))
    send = bus.publisher("concord/arm/threads")
    for _ in range(50):
        send(b"x")
        time.sleep(0.01)
    print("runtime", os.environ.get("ZENOH_RUNTIME", ""), "threads", len(os.listdir("/proc/self/task")), flush=True)
    bus.close()
    """
)


def test_a_process_runs_zenoh_on_concord_s_runtime_unless_told_otherwise(plant: tuple[Bus, str],
                                                                         procs: Procs) -> None:
    """bus_config.defaults.ZENOH_RUNTIME takes effect: a process that names no runtime runs zenoh on fewer
    threads than one given zenoh's own (``()``: its tx, rx and other runtimes apart, as the router runs), the same
    work done."""
    _, endpoint = plant
    counts = {}
    for name, env in (("concord", {"ZENOH_RUNTIME": ""}), ("zenoh", {"ZENOH_RUNTIME": "()"})):
        proc = procs.start(name, ["-c", THREADS, endpoint], env=env)
        assert proc.wait(timeout=120) == 0, procs.logs()
        words = procs.log(name).split()
        counts[name] = int(words[words.index("threads") + 1])
    # the default is taken back out of the environment once zenoh has read it: what this process starts chooses
    # its own (a launcher's router runs zenoh's own runtimes); a runtime the environment named stays
    assert "runtime  threads" in procs.log("concord") and "runtime () threads" in procs.log("zenoh"), procs.logs()
    assert counts["concord"] < counts["zenoh"], counts


def test_bus_close_is_idempotent_and_closes_the_session(plant: tuple[Bus, str]) -> None:
    _, endpoint = plant
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name="x")
    bus.subscribe(K.tip(), lambda k, p: None)
    bus.declare_token(K.alive(1))
    bus.close()
    bus.close()
    assert bus.closed and bus.session.is_closed()


def test_undeclare_ends_delivery_but_keeps_the_session(plant: tuple[Bus, str]) -> None:
    """After undeclare() no sample arrives and the token is gone, yet the session is open until close().

    That nothing arrives is shown with a barrier: a subscriber declared on the same session after the
    undeclare gets the sample sent then and a sentinel behind it (one publisher, one key: in order), and the
    undeclared subscription's pump thread has ended, so no callback of it can still be on its way."""
    sender, endpoint = plant
    bus = Bus(open_session("peer", listen=[], connect=[endpoint]), name="x")
    got: list[bytes] = []
    threads = set(threading.enumerate())
    bus.subscribe(K.tip(), lambda k, p: got.append(p), delivery="thread")
    pump = [t for t in threading.enumerate() if t not in threads and t.name == f"sub {K.tip()}"]
    assert len(pump) == 1, pump
    bus.declare_token(K.alive(1))
    alive: list[bool] = []
    sender.watch_liveliness(K.alive(1), lambda k, a: alive.append(a))
    pub = sender.publisher(K.tip())
    assert pub.wait_matching(WAIT)
    pub(b"before")
    assert wait_until(lambda: got == [b"before"], WAIT)
    bus.undeclare()
    assert not bus.closed and not bus.session.is_closed()
    assert wait_until(lambda: not pub.matching, WAIT)
    assert wait_until(lambda: alive[-1:] == [False], WAIT)
    assert wait_until(lambda: not pump[0].is_alive(), WAIT), "the undeclared subscription still pumps"
    witness = bus.session.declare_subscriber(K.tip(), zenoh.handlers.FifoChannel(16))  # the open session's own
    try:
        assert pub.wait_matching(WAIT)
        pub(b"after")
        pub(b"sentinel")
        seen: list[bytes] = []

        def sentinel_seen() -> bool:
            while (sample := witness.try_recv()) is not None:
                seen.append(sample.payload.to_bytes())
            return seen[-1:] == [b"sentinel"]

        assert wait_until(sentinel_seen, WAIT), seen
    finally:
        witness.undeclare()
    assert seen == [b"after", b"sentinel"]  # "after" reached the process, behind nothing else
    assert got == [b"before"]
    bus.close()
    assert bus.closed and bus.session.is_closed()


# ======================================================================= process plumbing

_HUNG_SHUTDOWN = textwrap.dedent("""
    import sys, threading
    from bus_config.node.proc import StopFlag, exit_process
    stop = StopFlag(grace=float(sys.argv[1]))
    print("ready", flush=True)
    stop.wait(600.0)
    if sys.argv[2] == "hang":  # a shutdown stuck for good, as on a lock a dead callback holds
        lock = threading.Lock()
        lock.acquire()
        lock.acquire()
    exit_process(7)
""")


@pytest.mark.parametrize("shutdown", ["hang", "clean"])
def test_a_shutdown_that_hangs_is_ended_after_the_grace(shutdown: str, procs: Procs) -> None:
    """After SIGTERM a shutdown stuck for good ends by SIGALRM once the grace is over; a clean one keeps its code."""
    child = procs.start("child", ["-c", _HUNG_SHUTDOWN, "1.0", shutdown])
    assert procs.wait_log("child", "ready", 60.0), procs.logs()
    signalled = time.monotonic()
    child.send_signal(signal.SIGTERM)
    code = child.wait(timeout=120)
    after = time.monotonic() - signalled
    if shutdown == "hang":
        assert code == -signal.SIGALRM
        assert after >= 0.9  # not before the grace (alarm() has whole seconds; load only makes it later)
    else:
        assert code == 7


def test_exit_process_keeps_the_code_and_the_output(plant: tuple[Bus, str]) -> None:
    """A process that still has zenoh threads leaves with its own code and all of its output."""
    _, endpoint = plant
    script = textwrap.dedent(f"""
        import sys
        from bus_config.transport.bus import Bus
        from bus_config.node.proc import exit_process
        from bus_config.transport.session import open_session
        bus = Bus(open_session("peer", listen=[], connect=["{endpoint}"]), name="x")
        bus.subscribe("concord/arm/tip", lambda k, p: None)
        bus.close()
        print("out", end="")
        print("err", end="", file=sys.stderr)
        exit_process(3)
    """)
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert (done.returncode, done.stdout, done.stderr) == (3, "out", "err")


# ======================================================================= the delay fault, for real


def test_a_delayed_leader_s_terms_come_late_and_in_order(plant: tuple[Bus, str], procs: Procs,
                                                         tmp_path: Path) -> None:
    """``concord up --fault delay:leader=...`` in a real process: after SIGUSR1 every term the leader sends
    arrives at least the delay after the tip it answers (the lower bound holds under any load), in order."""
    bus, endpoint = plant
    faults = tmp_path / "faults"
    faults.mkdir()
    terms: list[tuple[int, float]] = []
    bus.subscribe(K.term(), lambda k, p: terms.append((codec.decode("term", p).tick, time.monotonic())))
    tips = bus.publisher(K.tip())
    leader = procs.module("leader", "tip_leader", "--connect", endpoint, "--target", "0", "3", "0",
                          env={"CONCORD_FAULT_DIR": str(faults)})
    assert procs.wait_log("leader", "up:", 60.0) and tips.wait_matching(60.0), procs.logs()
    up = next(ln for ln in procs.log("leader").splitlines() if " up: " in ln)  # said once it has subscribed
    assert f"subscribed {K.tip()}, {K.target()}" in up, up
    tips(valid("tip", tick=1))
    assert wait_until(lambda: terms and terms[0][0] == 1, 60.0), procs.logs()  # no delay yet

    delay = 0.5
    (faults / "leader.delay").write_text(str(delay))
    leader.send_signal(signal.SIGUSR1)
    assert procs.wait_log("leader", "held back 0.500 s", 60.0), procs.logs()
    sent: dict[int, float] = {}
    for tick in range(2, 12):
        sent[tick] = time.monotonic()
        tips(valid("tip", tick=tick))
        time.sleep(0.02)
    assert wait_until(lambda: any(t == 11 for t, _ in terms), 120.0), (terms, procs.logs())
    order = [t for t, _ in terms]
    assert order == sorted(order)  # in order: each tick's term (and its re-sends) before the next tick's
    first = {t: at for t, at in reversed(terms)}
    assert set(range(2, 12)) <= set(first)
    early = {t: first[t] - sent[t] for t in range(2, 12) if first[t] - sent[t] < delay}
    assert not early, early  # none sooner than the delay after its tip


_SIGNAL_DURING_WAITS = textwrap.dedent("""
    import os, random, signal, sys, threading, time
    from bus_config.node.proc import StopFlag
    rounds = int(sys.argv[1])
    for k in range(rounds):
        stop = StopFlag(grace=None)
        delay = random.Random(k).uniform(0.0, 0.004)
        threading.Timer(delay, os.kill, (os.getpid(), signal.SIGTERM)).start()
        while not stop:  # the main thread's loop: short waits, as NodeRuntime.run's
            stop.wait(0.0)  # the Event's lock is held for most of a wait that does not block
        assert stop.signal == signal.SIGTERM
        stop.close()
    print("all", rounds, flush=True)
""")


def test_a_stop_signal_during_the_main_thread_s_waits_never_deadlocks(procs: Procs) -> None:
    """The handler ran on the main thread inside ``Event.wait`` while that thread held the Event's own lock,
    and ``Event.set`` waited for it for good (a plant's py-spy dump: ``Condition.__exit__`` ->
    ``StopFlag._handle`` -> ``Event.set`` -> ``Condition.__enter__``): a killed launcher's plant hung until
    the backstop, with no figures.  The handler takes no lock now; 2 000 signals, each at a random moment of a
    loop of waits that do not block (the old flag deadlocked within the first few hundred), each end their
    loop."""
    rounds = 2000
    child = procs.start("child", ["-c", _SIGNAL_DURING_WAITS, str(rounds)])
    try:
        code = child.wait(timeout=120)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"deadlocked: {procs.log('child')[-2000:]}") from None
    assert code == 0 and f"all {rounds}" in procs.log("child"), procs.log("child")[-2000:]
