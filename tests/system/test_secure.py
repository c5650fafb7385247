"""The secure bus on a real router with real processes: authentication, per-identity access control, TLS on the
wire, fuzzing.  Every test starts its own router (or ``concord up --secure``) on free ports and ends every
process it started by PID.  See docs/secure.md; the access control as data: tests/unit/concord/test_config.py.

A forgery that must not arrive is sent, then a genuine message after it on a path the forgery would share; the
check waits for the genuine one, so nothing here waits for a wall time to pass before it may fail.
"""

from __future__ import annotations

import json
import random
import socket
import stat
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from fuzzing import RandomSource, hostile, rot_z, valid
from proc_helpers import Up, endpoint_of, last_json, pid_alive, read_pids, require_tool, run_cli
from spawn import Procs, wait_until

from bus_config.transport.bus import Bus
from bus_config.transport.secure import Creds, load_creds, write_creds
from bus_config.transport.session import LOGIN_HINT, BusUnavailableError, build_config, free_port, open_session
from bus_config.wire import codec
from bus_config.wire.codec import BadMessage
from bus_config.wire.keys import Keys

pytestmark = pytest.mark.slow

K = Keys("arm")
CONTRACT = ("final_error", "final_lengths", "final_p_global", "final_tip", "initial_error")
MARK = 4242.4242  # a value no genuine message carries: forged payloads are recognisable by it
MARK_BYTES = struct.pack("<d", MARK)  # as protobuf puts a double on the wire
SETTLE = 0.3  # s after the genuine message: only how long a broken access control has to show (never a failure)


def open_as(creds: Creds, identity: str, endpoint: str, name: str = "") -> Bus:
    """A Bus logged in to the router as ``identity``."""
    return Bus.open(str(creds.profile(identity)), connect=[endpoint], robot="arm", name=name or identity)


class Watch:
    """A subscription that keeps every (key, payload) it gets."""

    def __init__(self, bus: Bus, keyexpr: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        bus.subscribe(keyexpr, self._on)

    def _on(self, key: str, payload: bytes) -> None:
        with self.lock:
            self.got.append((key, payload))

    def keys(self) -> set[str]:
        with self.lock:
            return {k for k, _ in self.got}

    def has(self, needle: bytes) -> bool:
        with self.lock:
            return any(needle in p for _k, p in self.got)

    def marked(self) -> list[str]:
        """Keys of the received payloads that carry MARK (forged ones)."""
        with self.lock:
            return sorted({k for k, p in self.got if MARK_BYTES in p or b"forged-by-test" in p})


def can_open(creds: Creds, endpoint: str, **over: object) -> bool:
    """Whether the viewer's profile, with ``over`` changed, opens a session on ``endpoint``."""
    cfg = build_config(str(creds.profile("viewer")), connect=[endpoint], extra={"connect/timeout_ms": 1500})
    for key, value in over.items():
        cfg.insert_json5(key, json.dumps(value))
    try:
        zenoh.open(cfg).close()
    except zenoh.ZError:
        return False
    return True


# ======================================================================= a router of our own


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Creds:
    return write_creds(tmp_path_factory.mktemp("creds") / "c", "arm", 8)


def start_router(procs: Procs, profile: Path, endpoint: str) -> None:
    procs.module("router", "bus_config.transport.router", "--profile", str(profile), "--listen", endpoint)
    assert procs.wait_log("router", "listening on", 60), procs.logs()


@pytest.fixture()
def router(creds: Creds, procs: Procs) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start_router(procs, creds.router_profile, endpoint)
    yield endpoint


def test_wrong_password_or_unknown_user_cannot_connect(creds: Creds, router: str) -> None:
    def attempt(**over: object) -> bool:
        return can_open(creds, router, **over)

    assert attempt()  # the genuine login
    assert not attempt(**{"transport/auth/usrpwd/password": "not-the-password"})
    assert not attempt(**{"transport/auth/usrpwd/user": "mallory"})
    seg3 = creds.dictionary.read_text().splitlines()[2].split(":", 1)[1]
    assert not attempt(**{"transport/auth/usrpwd/password": seg3})  # another identity's password
    assert not attempt(**{"transport/auth/usrpwd/user": None, "transport/auth/usrpwd/password": None})


def test_a_login_that_fails_says_a_refused_login_looks_like_no_router(creds: Creds, router: str) -> None:
    """zenoh gives one error for a refused login and an absent router: the line says which causes fit."""
    nobody = f"tcp/127.0.0.1:{free_port()}"
    with pytest.raises(BusUnavailableError) as refused:
        open_session(str(creds.profile("viewer")), connect=[nobody], extra={"connect/timeout_ms": 1500})
    assert str(refused.value).startswith("cannot open the bus") and str(refused.value).endswith(LOGIN_HINT)
    with pytest.raises(BusUnavailableError) as open_bus:  # no login in the profile: no such hint
        open_session("client", connect=[nobody], extra={"connect/timeout_ms": 1500})
    assert LOGIN_HINT not in str(open_bus.value)


def test_identities_reach_exactly_their_keys(creds: Creds, router: str) -> None:
    """Segment 3 reaches its neighbours and the recorder with its own state, and nobody with anyone else's keys."""
    opened: list[Bus] = []
    try:
        def login(identity: str) -> Bus:
            bus = open_as(creds, identity, router)
            opened.append(bus)
            return bus

        viewer, recorder, plant, seg4 = login("viewer"), login("recorder"), login("plant"), login("seg4")
        watches = {"viewer": Watch(viewer, "concord/arm/**"), "recorder": Watch(recorder, "concord/arm/**"),
                   "plant": Watch(plant, K.seg_all("cmd")), "plant-control": Watch(plant, K.control()),
                   "seg4-state": Watch(seg4, K.state(3)), "seg4-sense": Watch(seg4, K.sense(4))}
        attacker = login("seg3")
        own = attacker.publisher(K.state(3))

        def genuine(tick: int) -> bool:  # the attacker's own state, tick ``tick``, reached everyone it may reach
            needle = codec.encode_state(tick, 0, 3, [1.0, 0.0, 0.0], rot_z(0.3))
            own(needle)
            return all(watches[w].has(needle) for w in ("viewer", "seg4-state", "recorder"))

        assert wait_until(lambda: genuine(1), 30.0)  # the routes are up before any forgery goes out
        forged = [(K.cmd(7), codec.encode_cmd(1, 0, 7, [MARK, 0, 0], [0, 0, 0])),
                  (K.sense(4), codec.encode_sense(1, 0, 4, 0.0, [MARK, 0, 0], rot_z(0.3), True, True)),
                  (K.tip(), codec.encode_tip(1, 0, 0.0, [MARK, 0, 0], rot_z(0.3), 8, 8)),
                  (K.term(), codec.encode_term(1, 0, 8, [MARK, 0, 0])),
                  (K.control(), codec.encode_control("stop forged-by-test")),
                  (K.event(), codec.encode_event("forged-by-test", "plant")),
                  (K.state(7), codec.encode_state(1, 0, 7, [MARK, 0, 0], rot_z(0.3)))]
        pubs = {key: attacker.publisher(key) for key, _payload in forged}
        for _ in range(20):
            for key, payload in forged:
                attacker.put(key, payload)  # a one-off put, and a declared publisher's
                pubs[key](payload)
        assert wait_until(lambda: genuine(2), 30.0)  # sent after the forgeries, from the same session
        time.sleep(SETTLE)
        for name, w in watches.items():
            assert w.marked() == [], (name, w.marked())
        assert watches["plant"].got == [] and watches["plant-control"].got == [] and watches["seg4-sense"].got == []
    finally:
        for bus in opened:
            bus.close()


def test_viewer_receives_but_cannot_publish(creds: Creds, router: str) -> None:
    opened: list[Bus] = []
    try:
        plant, leader, recorder, viewer = (open_as(creds, n, router) for n in ("plant", "leader", "recorder", "viewer"))
        writer = open_as(creds, "viewer", router, "viewer-writer")  # the same identity, with no subscription
        opened += [plant, leader, recorder, viewer, writer]
        seen = Watch(viewer, "concord/arm/**")
        sinks = [Watch(plant, K.seg_all("cmd")), Watch(plant, K.control()), Watch(leader, K.target()),
                 Watch(leader, K.tip()), Watch(recorder, "concord/arm/**")]
        tip = plant.publisher(K.tip())
        assert tip.wait_matching(30.0)
        for k in range(5):
            tip(codec.encode_tip(k, 0, k * 0.01, [0.5, 2.5, 0.0], rot_z(0.3), 8, 8))
        assert wait_until(lambda: len(seen.got) >= 5 and len(sinks[3].got) >= 5, 30.0)  # the viewer gets data
        for key, payload in [(K.target(), codec.encode_target([[MARK, 0, 0]])), (K.control(), codec.encode_control(
                "stop forged-by-test")), (K.cmd(1), codec.encode_cmd(0, 0, 1, [MARK, 0, 0], [0, 0, 0])),
                (K.event(), codec.encode_event("forged-by-test", "viewer")),
                (K.tip(), codec.encode_tip(9, 0, 0.0, [MARK, 0, 0], rot_z(0.3), 8, 8))]:
            for _ in range(10):
                viewer.put(key, payload)
                writer.put(key, payload)
            pub = writer.publisher(key)
            assert not pub.wait_matching(0.3)  # the router tells the viewer of no subscriber at all
            pub(payload)
        last = codec.encode_tip(5, 0, 0.05, [0.5, 2.5, 0.0], rot_z(0.3), 8, 8)
        tip(last)  # a genuine tip after the forgeries, through the same router
        assert wait_until(lambda: any(p == last for _k, p in sinks[3].got) and sinks[4].has(last), 30.0)
        time.sleep(SETTLE)
        for w in sinks:
            assert w.marked() == []
        assert sinks[0].got == [] and sinks[1].got == [] and sinks[2].got == []
        assert len(sinks[3].got) == 6  # the leader got the genuine tips only
    finally:
        for bus in opened:
            bus.close()


def test_an_agent_that_hears_no_plant_says_so(procs: Procs) -> None:
    """An agent with no --profile against the secure router is a peer the router never links: it opens,
    hears nothing, and after 10 s its log says so (docs/secure.md) instead of waiting in silence."""
    procs.module("seg1", "segment_agent", "--index", "1", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert procs.wait_log("seg1", "no sense from the plant within 10 s", timeout=60), procs.log("seg1")
    assert procs.procs["seg1"].poll() is None  # it keeps waiting for a plant


# ======================================================================= a secure run


@pytest.fixture(scope="module")
def secure_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict, dict, Path, str]]:
    flags = ["--segments", "3", "--target", "-1.5", "2", "--duration", "9", "--json"]
    sim = run_cli(["sim", *flags])
    assert sim.returncode == 0, sim.stderr
    run_dir = tmp_path_factory.mktemp("secure") / "run"
    with Up([*flags, "--secure"], run_dir) as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-3000:]
        yield last_json(sim.stdout), up.summary(), run_dir, up.stdout + up.stderr


def test_secure_run_equals_the_open_one(secure_run) -> None:
    ref, dist, run_dir, out = secure_run
    assert dist["converged"] and ref["converged"]
    assert dist["ticks"] == ref["ticks"] == 900
    for key in CONTRACT:
        assert dist[key] == ref[key], key  # bit for bit
    assert dist["topology"] == "router" and dist["secure"]["access_control"] == "default deny"
    assert set(dist["processes"]) == {"router", "plant", "leader", "recorder", "seg1", "seg2", "seg3"}
    assert f"; {len(dist['processes'])} processes; " in out.splitlines()[0]  # the start line counts the router
    assert dist["rejected_messages"] == 0 and dist["stale_rounds"] == 0
    recorder_log = (run_dir / "logs" / "recorder.log").read_text()
    assert dist["exit_codes"] == dict.fromkeys(dist["processes"], 0), recorder_log[-2000:]
    assert dist["recorder"]["messages"] > 900 * 8  # a client like everyone, it got every tick's traffic
    for name in ("plant", "leader", "recorder", "seg1", "seg3"):  # each logged in and ran to the end
        assert "STATS" in (run_dir / "logs" / f"{name}.log").read_text()
    assert json.loads((run_dir / "bus.json").read_text())["endpoint"].startswith("tcp/127.0.0.1:")


def test_credentials_are_private_and_no_password_leaks(secure_run) -> None:
    _ref, _dist, run_dir, output = secure_run
    creds_dir = run_dir / "creds"
    assert stat.S_IMODE(creds_dir.stat().st_mode) == 0o700
    for path in creds_dir.rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) == (0o700 if path.is_dir() else 0o600), path
    passwords = [line.split(":", 1)[1].encode() for line in (creds_dir / "dictionary.txt").read_text().splitlines()]
    assert len(passwords) == 8
    outside = [p for p in run_dir.rglob("*") if p.is_file() and creds_dir not in p.parents]
    assert any(p.suffix == ".mcap" for p in outside) and any(p.suffix == ".log" for p in outside)
    for path in outside:
        data = path.read_bytes()
        assert not [pw for pw in passwords if pw in data], path
    assert not [pw for pw in passwords if pw in output.encode()]


# ======================================================================= secure and attacked


def _attack(attacker: Bus, viewer: Bus, stop: threading.Event, sent: dict) -> None:
    """Segment 3's forgeries (segment 7's commands for every tick, its sense, the tip) and the viewer's stop."""
    rot = rot_z(0.3)
    tick = 0
    while not stop.is_set():
        for t in range(tick, tick + 20):
            attacker.put(K.cmd(7), codec.encode_cmd(t, 0, 7, [50.0, 50.0, 0.0], [0.0, 0.0, 30.0]))
            attacker.put(K.sense(7), codec.encode_sense(t, 0, 7, t * 0.01, [MARK, 0, 0], rot, True, False, True))
            attacker.put(K.tip(), codec.encode_tip(t, 0, t * 0.01, [MARK, 0, 0], rot, 7, 7))
            viewer.put(K.control(), codec.encode_control("stop"))
            sent["n"] += 4
        tick = (tick + 20) % 400
        time.sleep(0.001)


ATTACK_FLAGS = ["--segments", "7", "--target", "-3", "4", "--duration", "3", "--json"]


def test_attacks_during_a_secure_run_change_nothing(creds: Creds, tmp_path: Path) -> None:
    """Segment 3 forges segment 7's commands (every tick of the run), the plant's sense and tip; the
    viewer sends ``stop``.  The run's result equals the in-process simulation bit for bit."""
    sim = last_json(run_cli(["sim", *ATTACK_FLAGS]).stdout)
    run_dir = tmp_path / "run"
    stop = threading.Event()
    sent = {"n": 0}
    with Up([*ATTACK_FLAGS, "--secure", "--creds", str(creds.directory), "--no-record"], run_dir) as up:
        endpoint = endpoint_of(run_dir)
        attacker, viewer = open_as(creds, "seg3", endpoint, "attacker"), open_as(creds, "viewer", endpoint, "evil")
        observer = Watch(viewer, "concord/arm/**")
        thread = threading.Thread(target=_attack, args=(attacker, viewer, stop, sent), daemon=True)
        thread.start()
        passwords = [line.split(":", 1)[1].encode() for line in creds.dictionary.read_text().splitlines()]
        for pid in up.wait_children(7 + 3).values():  # a password is never on a command line: paths only
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
            assert b"--profile" in cmdline and not [pw for pw in passwords if pw in cmdline]
        code = up.wait(timeout=300)
        stop.set()
        thread.join(5)
        marked = observer.marked()
        attacker.close()
        viewer.close()
        assert code in (0, 1), up.stderr[-3000:]
        dist = up.summary()
    assert sent["n"] > 1000
    assert dist["status"] == "ok" and dist["ticks"] == sim["ticks"]  # the viewer's "stop" reached nobody
    for key in CONTRACT:
        assert dist[key] == sim[key], key  # no forged command moved segment 7: bit for bit
    assert marked == [] and len(observer.got) > 1000  # the viewer saw the run, and none of the forgeries
    assert dist["rejected_messages"] == 0  # nothing forged even reached a process


def test_the_same_attacks_succeed_on_an_open_bus(tmp_path: Path) -> None:
    """The control experiment: on the default peer bus anyone may publish anything, and the attack works."""
    run_dir = tmp_path / "run"
    stop = threading.Event()
    sent = {"n": 0}
    with Up([*ATTACK_FLAGS, "--duration", "30", "--no-record"], run_dir) as up:
        endpoint = endpoint_of(run_dir)
        attacker = Bus.open("peer", listen=[], connect=[endpoint], name="attacker")
        viewer = Bus.open("peer", listen=[], connect=[endpoint], name="evil")
        thread = threading.Thread(target=_attack, args=(attacker, viewer, stop, sent), daemon=True)
        thread.start()
        code = up.wait(timeout=300)
        stop.set()
        thread.join(5)
        attacker.close()
        viewer.close()
        dist = up.summary()
    assert code == 3 and dist["status"] == "stopped" and dist["ticks"] < 3000  # the forged "stop" got through


def test_an_agent_whose_login_is_refused_at_the_start_fails_the_run_with_exit_2(tmp_path: Path) -> None:
    """A wrong password: the agent exits 2 after its connect timeout; up stops the start there and says
    which process refused what, instead of waiting --start-timeout and running without it."""
    creds = write_creds(tmp_path / "c", "arm", 3)
    profile = creds.profile("seg3")
    text = profile.read_text()
    password = json.loads("".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//")))[
        "transport"]["auth"]["usrpwd"]["password"]
    profile.write_text(text.replace(password, "not-" + password))
    run_dir = tmp_path / "run"
    done = run_cli(["up", "--creds", str(creds.directory), "--segments", "3", "--duration", "5", "--no-record",
                    "--json", "--run-dir", str(run_dir)])
    assert done.returncode == 2, done.stderr[-2000:]
    assert "seg3 refused its input at the start" in done.stderr, done.stderr[-2000:]
    assert "starting without" not in (run_dir / "logs" / "plant.log").read_text()  # not run without it
    assert last_json(done.stdout)["status"] == "failed"
    for pid in read_pids(run_dir).values():
        assert not pid_alive(pid)


# ======================================================================= fuzzing a running secure system


def _fuzz_keys(n: int) -> dict[str, tuple[str, str, int]]:
    """key -> (kind, identity allowed to put it, index)."""
    out = {K.tip(): ("tip", "plant", n), K.term(): ("term", "leader", n), K.target(): ("target", "operator", 0),
           K.control(): ("control", "operator", 0), K.event(): ("event", "operator", 0)}
    for i in range(1, n + 1):
        out[K.sense(i)] = ("sense", "plant", i)
        out[K.state(i)] = ("state", f"seg{i}", i)
        out[K.cmd(i)] = ("cmd", f"seg{i}", i)
    return out


def _plausible(kind: str, payload: bytes, now: int, n: int) -> bool:
    """A payload that is a valid message a genuine sender could send now: content, not hostile input.

    Such forgeries only authentication stops (the insider here holds the real credentials); the
    fuzzer leaves them out so the run's outcome stays the genuine one.
    """
    try:
        msg = codec.decode(kind, payload)  # the most lenient decode any process applies
    except BadMessage:
        return False
    if kind in ("target", "control"):
        return True  # a valid target or stop is an operator's command
    tick = getattr(msg, "tick", None)
    return tick is not None and kind != "event" and now - 3 <= tick <= now + 500  # wide: the fuzzer's clock lags


def test_fuzzed_payloads_against_a_running_secure_system(tmp_path: Path) -> None:
    n, per_key = 3, 10_000
    run_dir = tmp_path / "run"
    flags = ["--segments", str(n), "--target", "-1.5", "2", "--duration", "600", "--json", "--secure"]
    sessions: dict[str, Bus] = {}
    with Up(flags, run_dir) as up:
        endpoint = endpoint_of(run_dir)  # written after the credentials and the router
        creds = load_creds(run_dir / "creds")
        now = {"tick": 0}

        def on_tip(_key: str, payload: bytes) -> None:  # the plant's clock, which the fuzzed tips must not move
            try:
                tick = codec.decode("tip", payload).tick
            except BadMessage:
                return
            if now["tick"] < tick <= now["tick"] + 5 or (now["tick"] == 0 and tick < 1000):
                now["tick"] = tick

        viewer = sessions["viewer"] = open_as(creds, "viewer", endpoint, "fuzz-viewer")
        viewer.subscribe(K.tip(), on_tip)
        assert wait_until(lambda: now["tick"] > 50, 120), up.stderr
        pids = read_pids(run_dir)
        table = _fuzz_keys(n)
        for _kind, who, _i in table.values():
            if who not in sessions:
                sessions[who] = open_as(creds, who, endpoint, f"fuzz-{who}")
        pubs = {key: sessions[who].publisher(key) for key, (_k, who, _i) in table.items()}
        unmatched = [key for key, pub in pubs.items() if key != K.event() and not pub.wait_matching(30.0)]
        assert not unmatched, unmatched  # every fuzzed key reaches its receivers
        rng = RandomSource(random.Random(20261213))
        sent = skipped = 0
        for key, (kind, _who, i) in table.items():
            done = 0
            while done < per_key:
                tick = now["tick"]
                base = valid(kind, tick=tick, index=max(i, 1), n=n, points=[[-1.5, 2.0, 0.0]])
                payload = hostile(rng, kind, base, tick=tick, n=n)
                if _plausible(kind, payload, tick, n):
                    skipped += 1
                    continue
                pubs[key](payload)
                done += 1
            sent += done
        tick_after = now["tick"]
        assert wait_until(lambda: now["tick"] > tick_after, 60), "the run stopped moving"
        alive = {name: pid_alive(pid) for name, pid in pids.items()}
        settled = max(1300, tick_after + 1500)  # 15 s of sim time after the fuzz: any disturbance has decayed
        assert wait_until(lambda: now["tick"] >= settled, 300), now
        stopper = sessions["operator"].publisher(K.control())
        stopper(codec.encode_control("stop"))
        code = up.wait(timeout=120)
        for bus in sessions.values():
            bus.close()
        dist = up.summary()
    print(f"fuzz: {sent} payloads sent ({skipped} plausible ones left out); run {dist['ticks']} ticks; "
          f"rejected {dist['rejected_by_process']}")
    assert all(alive.values()), alive
    assert code == 3 and dist["status"] == "stopped"  # stopped by the operator's genuine stop, after the fuzz
    assert dist["converged"], dist["final_error"]
    assert sent == per_key * len(table)
    rejected = dist["rejected_by_process"]
    for name in ("plant", "leader", "seg1", "seg2", "seg3"):
        assert rejected.get(name, 0) > 1000, rejected
    assert dist["rejected_messages"] == sum(rejected.values()) > 10_000
    assert dist["recorder"]["malformed"] > 10_000


# ======================================================================= TLS (openssl makes the certificates)


def test_tls_host_adds_to_the_default_names(tmp_path: Path) -> None:
    openssl = require_tool("openssl", "concord creds --tls makes its CA and router certificate with it")
    out = tmp_path / "creds"
    done = run_cli(["creds", "--segments", "2", "--out", str(out), "--tls", "--tls-host", "router.example",
                    "--tls-host", "10.1.2.3"])
    assert done.returncode == 0, done.stderr
    text = subprocess.run([openssl, "x509", "-in", str(out / "tls" / "router.pem"), "-noout", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    names = {n.strip() for n in text.splitlines()[-1].split(",")}
    assert names == {"DNS:localhost", "IP Address:127.0.0.1", "DNS:router.example", "IP Address:10.1.2.3"}, text


def test_tls_links_authenticate_the_router_and_carry_the_run(tmp_path: Path) -> None:
    require_tool("openssl", "the TLS credentials are made with it")
    creds = write_creds(tmp_path / "c", "arm", 2, tls=True)
    assert creds.tls is not None and not (creds.directory / "tls" / "ca.key").exists()  # the CA key is gone
    procs = Procs(tmp_path / "logs")
    port = free_port()
    try:
        start_router(procs, creds.router_profile, f"tls/127.0.0.1:{port}")

        def attempt(endpoint: str, **over: object) -> bool:
            return can_open(creds, endpoint, **over)

        assert attempt(f"tls/127.0.0.1:{port}")
        assert not attempt(f"tcp/127.0.0.1:{port}", **{"transport/link/protocols": ["tcp"]})  # no plain TCP
        other = write_creds(tmp_path / "other", "arm", 1, tls=True)  # a router certificate of another CA
        assert other.tls is not None
        assert not attempt(f"tls/127.0.0.1:{port}", **{"transport/link/tls/root_ca_certificate": str(other.tls.ca)})
    finally:
        procs.stop_all()
    flags = ["--segments", "3", "--target", "-1.5", "2", "--duration", "2", "--json"]
    sim = last_json(run_cli(["sim", *flags]).stdout)
    with Up([*flags, "--secure", "--tls", "--no-record"], tmp_path / "run") as up:
        assert up.wait(timeout=300) in (0, 1), up.stderr[-3000:]
        dist = up.summary()
    assert dist["secure"]["tls"] is True
    assert json.loads((tmp_path / "run" / "bus.json").read_text())["endpoint"].startswith("tls/")
    for key in CONTRACT:
        assert dist[key] == sim[key], key  # bit for bit


class Relay:
    """A TCP relay in front of the router: each client connection is piped to it, and its bytes kept."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.upstream = bytearray()  # client to router
        self.downstream = bytearray()
        self.lock = threading.Lock()
        self.sockets: list[socket.socket] = [self.listener]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            server = socket.create_connection(("127.0.0.1", self.target))
            self.sockets += [client, server]
            threading.Thread(target=self._pipe, args=(client, server, self.upstream), daemon=True).start()
            threading.Thread(target=self._pipe, args=(server, client, self.downstream), daemon=True).start()

    def _pipe(self, src: socket.socket, dst: socket.socket, kept: bytearray) -> None:
        try:
            while data := src.recv(65536):
                with self.lock:
                    kept.extend(data)
                dst.sendall(data)
        except OSError:
            pass

    def captured(self) -> bytes:
        with self.lock:
            return bytes(self.upstream) + bytes(self.downstream)

    def close(self) -> None:
        for s in self.sockets:
            s.close()


@pytest.mark.parametrize("tls", [True, False], ids=["tls", "plain-tcp"])
def test_tls_encrypts_the_payloads_on_the_wire(tmp_path: Path, tls: bool) -> None:
    """The operator's target, relayed through a TCP relay that keeps every byte: under TLS neither its marked
    coordinate nor its key nor a password crosses the wire readable; over plain TCP (the control) they do."""
    if tls:
        require_tool("openssl", "the TLS credentials are made with it")
    creds = write_creds(tmp_path / "c", "arm", 2, tls=tls)
    scheme = "tls" if tls else "tcp"
    procs = Procs(tmp_path / "logs")
    port = free_port()
    relay = None
    buses: list[Bus] = []
    try:
        start_router(procs, creds.router_profile, f"{scheme}/127.0.0.1:{port}")
        relay = Relay(port)
        viewer = open_as(creds, "viewer", f"{scheme}/127.0.0.1:{port}")
        operator = open_as(creds, "operator", f"{scheme}/127.0.0.1:{relay.port}")  # through the relay
        buses += [viewer, operator]
        seen = Watch(viewer, K.target())
        target = codec.encode_target([[MARK, 1.0, 0.0]])
        pub = operator.publisher(K.target())
        assert pub.wait_matching(30.0)
        pub(target)
        assert wait_until(lambda: seen.has(target), 30.0)  # it went through the relay to the viewer
        wire = relay.captured()
        password = next(line.split(":", 1)[1] for line in creds.dictionary.read_text().splitlines()
                        if line.startswith("operator:")).encode()
        readable = {"marked coordinate": MARK_BYTES in wire, "key": K.target().encode() in wire,
                    "password": password in wire}
        assert len(wire) > len(target)
        if tls:
            assert not any(readable.values()), readable
        else:
            assert readable["marked coordinate"] and readable["key"], readable
    finally:
        for bus in buses:
            bus.close()
        if relay is not None:
            relay.close()
        procs.stop_all()


def test_secure_launch_checks_the_certificate_date_and_warns_of_readable_credentials(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    require_tool("openssl", "the certificate's date is checked with it")
    from concord.cli.creds import _expired, secure_launch

    creds = write_creds(tmp_path / "c", "arm", 2, tls=True)
    assert creds.tls is not None
    assert not _expired(creds.tls.certificate)  # fresh
    assert _expired(creds.tls.certificate, within=100 * 365 * 86400)  # but not good for a hundred years
    secure_launch(tmp_path / "run", 2, "arm", creds_dir=str(creds.directory), tls=True)
    assert "can be read by other users" not in capsys.readouterr().err
    (creds.directory / "dictionary.txt").chmod(0o644)
    secure_launch(tmp_path / "run", 2, "arm", creds_dir=str(creds.directory), tls=True)
    err = capsys.readouterr().err
    assert "dictionary.txt" in err and "can be read by other users" in err
