"""The secure bus on a real router with real processes: authentication, per-identity access control, fuzzing.

Every test starts its own router (or ``concord up --secure``) on free ports and ends every
process it started by PID.  See docs/secure.md.
"""

from __future__ import annotations

import json
import random
import shutil
import stat
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from fuzzing import RandomSource, hostile, valid
from proc_helpers import Up, last_json, pid_alive, read_pids, run_cli
from spawn import Procs, wait_until

from bus_config.transport.bus import Bus
from bus_config.transport.secure import Creds, access_control, grants, identities, load_creds, write_creds
from bus_config.transport.session import LOGIN_HINT, BusUnavailableError, build_config, free_port, open_session
from bus_config.wire import codec, keys
from bus_config.wire.codec import BadMessage

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
K = keys.Keys("arm")
CONTRACT = ("final_error", "final_lengths", "final_p_global")
MARK = 4242.4242  # a value no genuine message carries: forged payloads are recognisable by it


def _rel_equal(a, b, tol=1e-12) -> bool:
    if isinstance(a, list):
        return len(a) == len(b) and all(_rel_equal(x, y, tol) for x, y in zip(a, b, strict=True))
    return abs(a - b) <= tol * max(abs(a), abs(b), 1e-300)


def open_as(creds: Creds, identity: str, endpoint: str, name: str = "") -> Bus:
    """A Bus logged in to the router as ``identity``."""
    return Bus.open(str(creds.profile(identity)), connect=[endpoint], robot="arm", name=name or identity)


def endpoint_of(run_dir: Path, timeout: float = 60.0) -> str:
    """The router's endpoint from ``<run_dir>/bus.json``, once the launcher has written it whole."""
    found: dict[str, str] = {}

    def ready() -> bool:
        try:
            found["endpoint"] = json.loads((run_dir / "bus.json").read_text())["endpoint"]
        except (OSError, ValueError, KeyError):
            return False
        return True

    assert wait_until(ready, timeout), f"no {run_dir}/bus.json"
    return found["endpoint"]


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

    def marked(self) -> list[str]:
        """Keys of the received payloads that carry MARK (forged ones)."""
        needle = codec.encode_cmd(0, 0, 1, [MARK, 0, 0], [0, 0, 0])[-48:-40]  # MARK's 8 bytes
        with self.lock:
            return sorted({k for k, p in self.got if needle in p or b"forged-by-test" in p})


# ======================================================================= the ACL, as data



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

def test_acl_grants_follow_the_design() -> None:
    g = grants("arm", 5)
    p = "concord/arm"
    assert g["seg3"].put == (f"{p}/seg/3/state", f"{p}/seg/3/cmd")
    assert set(g["seg3"].sub) == {f"{p}/seg/3/sense", f"{p}/seg/2/state", f"{p}/seg/4/state", f"{p}/leader/term"}
    assert g["seg3"].tokens == (f"{p}/seg/3/alive",)
    assert set(g["seg1"].sub) == {f"{p}/seg/1/sense", f"{p}/seg/2/state", f"{p}/leader/term"}
    assert set(g["plant"].put) == {f"{p}/seg/{i}/sense" for i in range(1, 6)} | {f"{p}/tip", f"{p}/event"}
    assert set(g["leader"].put) == {f"{p}/leader/term", f"{p}/event"} and g["leader"].tokens == (f"{p}/leader/alive",)
    assert g["viewer"].put == () and g["viewer"].tokens == () and g["recorder"].put == ()
    assert grants("arm", 5, bridge=True)["seg3"].sub[1] == f"{p}/seg/*/state"
    acl = access_control("arm", 5)
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert {s["id"] for s in acl["subjects"]} == set(identities(5))
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    # writer-side filtering: segment 3's publishers learn of the recorder's and its neighbours' subscriptions
    assert rules["seg3.put-match"]["key_exprs"] == [f"{p}/**", f"{p}/seg/*/cmd", f"{p}/seg/3/state"]
    for policy in acl["policies"]:
        assert set(policy["rules"]) <= set(rules) and policy["subjects"] == [policy["id"]]


def test_shipped_example_profile_is_what_the_generator_writes() -> None:
    shipped = json.loads("".join(line for line in (ROOT / "bus_config" / "profiles" / "secure-router.json5")
                                 .read_text().splitlines(keepends=True) if not line.lstrip().startswith("//")))
    assert shipped["access_control"] == access_control("arm", 5)
    assert shipped["transport"]["auth"]["usrpwd"]["dictionary_file"] == "dictionary.txt"


def test_creds_command_writes_private_files_and_prints_no_password(tmp_path: Path) -> None:
    out = tmp_path / "creds"
    done = run_cli(["creds", "--segments", "3", "--out", str(out), "--json"])
    assert done.returncode == 0, done.stderr
    info = last_json(done.stdout)
    assert set(info["profiles"]) == {"seg1", "seg2", "seg3", "plant", "leader", "recorder", "viewer", "operator"}
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for path in out.rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) == (0o700 if path.is_dir() else 0o600), path
    passwords = [line.split(":", 1)[1] for line in (out / "dictionary.txt").read_text().splitlines()]
    assert len(passwords) == 8 and len(set(passwords)) == 8 and all(len(pw) >= 32 for pw in passwords)
    assert not [pw for pw in passwords if pw in done.stdout or pw in done.stderr]
    again = run_cli(["creds", "--segments", "3", "--out", str(out)])
    assert again.returncode == 2 and "not empty" in again.stderr and len(again.stderr.splitlines()) == 1
    bad = run_cli(["creds", "--segments", "0", "--out", str(tmp_path / "x")])
    assert bad.returncode == 2 and "--segments" in bad.stderr


@pytest.mark.parametrize(("argv", "words"), [
    (["--tls", "--tls-host", ""], "--tls-host: '' is not a host name"),
    (["--tls", "--tls-host", "a b"], "--tls-host: 'a b' is not a host name"),
    (["--tls-host", "router.example"], "--tls-host: only with --tls"),
])
def test_creds_refuses_bad_tls_hosts_before_writing(tmp_path: Path, argv: list[str], words: str) -> None:
    out = tmp_path / "creds"
    done = run_cli(["creds", "--segments", "2", "--out", str(out), *argv])
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1, done.stderr
    assert words in done.stderr, done.stderr
    assert not out.exists()


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")
def test_tls_host_adds_to_the_default_names(tmp_path: Path) -> None:
    out = tmp_path / "creds"
    done = run_cli(["creds", "--segments", "2", "--out", str(out), "--tls", "--tls-host", "router.example",
                    "--tls-host", "10.1.2.3"])
    assert done.returncode == 0, done.stderr
    text = subprocess.run(["openssl", "x509", "-in", str(out / "tls" / "router.pem"), "-noout", "-ext",
                           "subjectAltName"], capture_output=True, text=True, check=True).stdout
    names = {n.strip() for n in text.splitlines()[-1].split(",")}
    assert names == {"DNS:localhost", "IP Address:127.0.0.1", "DNS:router.example", "IP Address:10.1.2.3"}, text


# ======================================================================= a router of our own


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> Creds:
    return write_creds(tmp_path_factory.mktemp("creds") / "c", "arm", 8)


@pytest.fixture()
def router(creds: Creds, tmp_path: Path) -> Iterator[str]:
    procs = Procs(tmp_path / "logs")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.module("router", "bus_config.transport.router", "--profile", str(creds.router_profile), "--listen", endpoint)
    try:
        assert procs.wait_log("router", "listening on", 30), procs.logs()
        yield endpoint
    finally:
        procs.stop_all()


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


def test_an_agent_on_the_secure_bus_takes_its_index_from_its_credentials_not_a_claim(creds: Creds) -> None:
    """``--index auto`` with a profile that logs in is refused before any bus is opened."""
    import sys

    proc = subprocess.run([sys.executable, "-m", "segment_agent", "--index", "auto", "--profile",
                           str(creds.profile("seg3"))], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        "segment_agent: error: --index auto: on a secure bus an agent's credentials fix its index; give --index N"]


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
                   "plant": Watch(plant, K.cmd_all()), "plant-control": Watch(plant, K.control()),
                   "seg4-state": Watch(seg4, K.state(3)), "seg4-sense": Watch(seg4, K.sense(4))}
        attacker = login("seg3")
        time.sleep(0.5)
        forged = [(K.cmd(7), codec.encode_cmd(1, 0, 7, [MARK, 0, 0], [0, 0, 0])),
                  (K.sense(4), codec.encode_sense(1, 0, 4, 0.0, [MARK, 0, 0], valid_rotation(), True, True)),
                  (K.tip(), codec.encode_tip(1, 0, 0.0, [MARK, 0, 0], valid_rotation(), 8, 8)),
                  (K.term(), codec.encode_term(1, 0, 8, [MARK, 0, 0])),
                  (K.control(), codec.encode_control("stop forged-by-test")),
                  (K.event(), codec.encode_event("forged-by-test", "plant")),
                  (K.state(7), codec.encode_state(1, 0, 7, [MARK, 0, 0], valid_rotation()))]
        pubs = {key: attacker.publisher(key) for key, _payload in forged}
        for _ in range(20):
            for key, payload in forged:
                attacker.put(key, payload)  # a one-off put, and a declared publisher's
                pubs[key](payload)
        own = codec.encode_state(1, 0, 3, [1.0, 0.0, 0.0], valid_rotation())
        attacker.publisher(K.state(3))(own)
        assert wait_until(lambda: K.state(3) in watches["viewer"].keys() and K.state(3) in watches["seg4-state"].keys()
                          and K.state(3) in watches["recorder"].keys(), 10.0)
        time.sleep(0.5)
        for name, w in watches.items():
            assert w.marked() == [], (name, w.marked())
        assert watches["plant"].got == [] and watches["plant-control"].got == [] and watches["seg4-sense"].got == []
    finally:
        for bus in opened:
            bus.close()


def valid_rotation():
    from fuzzing import rot_z

    return rot_z(0.3)


def test_viewer_receives_but_cannot_publish(creds: Creds, router: str) -> None:
    opened: list[Bus] = []
    try:
        plant, leader, recorder, viewer = (open_as(creds, n, router) for n in ("plant", "leader", "recorder", "viewer"))
        writer = open_as(creds, "viewer", router, "viewer-writer")  # the same identity, with no subscription
        opened += [plant, leader, recorder, viewer, writer]
        seen = Watch(viewer, "concord/arm/**")
        sinks = [Watch(plant, K.cmd_all()), Watch(plant, K.control()), Watch(leader, K.target()),
                 Watch(leader, K.tip()), Watch(recorder, "concord/arm/**")]
        time.sleep(0.5)
        tip = plant.publisher(K.tip())
        tip.wait_matching(5.0)
        for k in range(5):
            tip(codec.encode_tip(k, 0, k * 0.01, [0.5, 2.5, 0.0], valid_rotation(), 8, 8))
        assert wait_until(lambda: len(seen.got) >= 5, 10.0)  # the viewer gets data
        for key, payload in [(K.target(), codec.encode_target([[MARK, 0, 0]])), (K.control(), codec.encode_control(
                "stop forged-by-test")), (K.cmd(1), codec.encode_cmd(0, 0, 1, [MARK, 0, 0], [0, 0, 0])),
                (K.event(), codec.encode_event("forged-by-test", "viewer")),
                (K.tip(), codec.encode_tip(9, 0, 0.0, [MARK, 0, 0], valid_rotation(), 8, 8))]:
            for _ in range(10):
                viewer.put(key, payload)
                writer.put(key, payload)
            pub = writer.publisher(key)
            assert not pub.wait_matching(0.3)  # the router tells the viewer of no subscriber at all
            pub(payload)
        time.sleep(0.8)
        for w in sinks:
            assert w.marked() == []
        assert sinks[0].got == [] and sinks[1].got == [] and sinks[2].got == []
        assert len(sinks[3].got) == 5  # the leader got the genuine tips only
    finally:
        for bus in opened:
            bus.close()


# ======================================================================= a secure run


@pytest.fixture(scope="module")
def secure_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict, dict, Path, str]]:
    flags = ["--segments", "3", "--target", "-1.5", "2", "--duration", "9", "--json"]
    sim = run_cli(["sim", *flags])
    assert sim.returncode == 0, sim.stderr
    run_dir = tmp_path_factory.mktemp("secure") / "run"
    t0 = time.monotonic()
    with Up([*flags, "--secure"], run_dir) as up:
        code = up.wait(timeout=300)
        assert code == 0, up.stderr[-3000:]
        wall = time.monotonic() - t0
        yield last_json(sim.stdout), up.summary(), run_dir, up.stdout + up.stderr
    print(f"secure run: {wall:.1f} s wall")


def test_secure_run_converges_like_the_open_one(secure_run) -> None:
    ref, dist, run_dir, _out = secure_run
    assert dist["converged"] and ref["converged"]
    assert dist["ticks"] == ref["ticks"] == 900
    for key in CONTRACT:
        assert _rel_equal(dist[key], ref[key]), key
    assert dist["topology"] == "router" and dist["secure"]["access_control"] == "default deny"
    assert set(dist["processes"]) == {"router", "plant", "leader", "recorder", "seg1", "seg2", "seg3"}
    assert dist["rejected_messages"] == 0 and dist["stale_rounds"] == 0
    recorder_log = (run_dir / "logs" / "recorder.log").read_text()
    assert dist["exit_codes"] == dict.fromkeys(dist["processes"], 0), recorder_log[-2000:]
    assert dist["recorder"]["messages"] > 3000  # the recorder, a client like everyone, got the traffic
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


def test_up_secure_with_given_creds_checks_them(tmp_path: Path) -> None:
    creds = write_creds(tmp_path / "c", "arm", 2)
    bad = run_cli(["up", "--segments", "3", "--secure", "--creds", str(creds.directory), "--duration", "1",
                   "--run-dir", str(tmp_path / "r")])
    assert bad.returncode == 2 and "--creds" in bad.stderr and "2 segment" in bad.stderr
    other = run_cli(["up", "--segments", "2", "--robot", "leg", "--creds", str(creds.directory), "--duration", "1",
                     "--run-dir", str(tmp_path / "r2")])
    assert other.returncode == 2 and "robot" in other.stderr
    assert load_creds(creds.directory).segments == 2


# ======================================================================= secure and attacked


def _attack(attacker: Bus, viewer: Bus, stop: threading.Event, sent: dict) -> None:
    """Segment 3's forgeries (segment 7's commands for every tick, its sense, the tip) and the viewer's stop."""
    rot = valid_rotation()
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
        assert _rel_equal(dist[key], sim[key]), key  # no forged command moved segment 7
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
    t0 = time.monotonic()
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
        assert wait_until(lambda: now["tick"] > 50, 60), up.stderr
        pids = read_pids(run_dir)
        table = _fuzz_keys(n)
        for _kind, who, _i in table.values():
            if who not in sessions:
                sessions[who] = open_as(creds, who, endpoint, f"fuzz-{who}")
        pubs = {key: sessions[who].publisher(key) for key, (_k, who, _i) in table.items()}
        time.sleep(0.5)
        rng = RandomSource(random.Random(20261213))
        sent = skipped = 0
        t_fuzz = time.monotonic()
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
        fuzz_wall = time.monotonic() - t_fuzz
        time.sleep(1.0)
        alive = {name: pid_alive(pid) for name, pid in pids.items()}
        tick_after = now["tick"]
        time.sleep(1.0)
        assert now["tick"] > tick_after, "the run stopped moving"
        settled = max(1300, tick_after + 1500)  # 15 s of sim time after the fuzz: any disturbance has decayed
        assert wait_until(lambda: now["tick"] >= settled, 180), now
        stopper = sessions["operator"].publisher(K.control())
        stopper(codec.encode_control("stop"))
        code = up.wait(timeout=120)
        for bus in sessions.values():
            bus.close()
        dist = up.summary()
    total = time.monotonic() - t0
    print(f"fuzz: {sent} payloads sent ({skipped} plausible ones left out) in {fuzz_wall:.1f} s; "
          f"run {dist['ticks']} ticks; rejected {dist['rejected_by_process']}; total {total:.1f} s")
    assert all(alive.values()), alive
    assert code == 3 and dist["status"] == "stopped"  # stopped by the operator's genuine stop, after the fuzz
    assert dist["converged"], dist["final_error"]
    assert sent == per_key * len(table)
    rejected = dist["rejected_by_process"]
    for name in ("plant", "leader", "seg1", "seg2", "seg3"):
        assert rejected.get(name, 0) > 1000, rejected
    assert dist["rejected_messages"] == sum(rejected.values()) > 10_000
    assert dist["recorder"]["malformed"] > 10_000
    assert total < 300  # about 20-30 s on 2 cores



# ======================================================================= TLS


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")
def test_tls_links_authenticate_the_router_and_carry_the_run(tmp_path: Path) -> None:
    creds = write_creds(tmp_path / "c", "arm", 2, tls=True)
    assert creds.tls is not None and not (creds.directory / "tls" / "ca.key").exists()  # the CA key is gone
    procs = Procs(tmp_path / "logs")
    port = free_port()
    procs.module("router", "bus_config.transport.router", "--profile", str(creds.router_profile), "--listen",
                 f"tls/127.0.0.1:{port}")
    try:
        assert procs.wait_log("router", "listening on", 30), procs.logs()

        def attempt(endpoint: str, **over: object) -> bool:
            return can_open(creds, endpoint, **over)

        assert attempt(f"tls/127.0.0.1:{port}")
        assert not attempt(f"tcp/127.0.0.1:{port}", **{"transport/link/protocols": ["tcp"]})  # no plain TCP
        other = write_creds(tmp_path / "other", "arm", 1, tls=True)  # a router certificate of another CA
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
        assert _rel_equal(dist[key], sim[key]), key


def test_credentials_that_were_moved_are_refused_up_front(tmp_path: Path) -> None:
    """The profiles name their files by absolute path: a copied directory's router read the original's
    dictionary, and every client timed out after 10 s. load_creds now names the stray path."""
    import shutil as _shutil

    write_creds(tmp_path / "a", "arm", 2)
    _shutil.copytree(tmp_path / "a", tmp_path / "b")
    with pytest.raises(ValueError, match=r"router.json5 names .*/a/dictionary.txt, outside this directory"):
        load_creds(tmp_path / "b")
    assert load_creds(tmp_path / "a").segments == 2
    done = run_cli(["up", "--creds", str(tmp_path / "b"), "--segments", "2", "--duration", "0.1",
                    "--run-dir", str(tmp_path / "run")])
    assert done.returncode == 2 and "outside this directory" in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()  # refused before anything ran


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl makes the certificates")
def test_secure_launch_checks_the_certificate_date_and_warns_of_readable_credentials(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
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


def test_a_damaged_profile_in_creds_is_bad_input_up_front(tmp_path: Path) -> None:
    """A client profile or the router's that zenoh cannot read is named at once, exit 2 (an agent used to
    die at its start while the run went on without it, 'converged', exit 0)."""
    write_creds(tmp_path / "c", "arm", 3)
    seg2 = tmp_path / "c" / "seg2.json5"
    seg2.write_text(seg2.read_text()[:100])
    with pytest.raises(ValueError, match=r"bad zenoh profile .*seg2.json5"):
        load_creds(tmp_path / "c")
    done = run_cli(["up", "--creds", str(tmp_path / "c"), "--segments", "3", "--duration", "0.1",
                    "--run-dir", str(tmp_path / "run")])
    assert done.returncode == 2 and "seg2.json5" in done.stderr, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not (tmp_path / "run").exists()
    (tmp_path / "c" / "router.json5").write_text("")
    with pytest.raises(ValueError, match=r"bad zenoh profile .*router.json5"):
        load_creds(tmp_path / "c")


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
    t0 = time.monotonic()
    done = run_cli(["up", "--creds", str(creds.directory), "--segments", "3", "--duration", "5", "--no-record",
                    "--json", "--run-dir", str(run_dir)])
    assert done.returncode == 2, done.stderr[-2000:]
    assert "seg3 refused its input at the start" in done.stderr, done.stderr[-2000:]
    assert time.monotonic() - t0 < 50  # not the 60 s start timeout
    assert last_json(done.stdout)["status"] == "failed"
    for pid in read_pids(run_dir).values():
        assert not pid_alive(pid)


def test_an_agent_given_another_segments_credentials_is_refused(creds: Creds) -> None:
    """seg2's profile with --index 3 would be denied every key by the access control: refused up front."""
    import sys

    proc = subprocess.run([sys.executable, "-m", "segment_agent", "--index", "3", "--profile",
                           str(creds.profile("seg2"))], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "logs in as seg2" in proc.stderr and "--index 2" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_an_agent_that_hears_no_plant_says_so(tmp_path: Path) -> None:
    """An agent with no --profile against the secure router is a peer the router never links: it opens,
    hears nothing, and after 10 s its log says so (docs/secure.md) instead of waiting in silence."""
    from bus_config.transport.session import free_port

    procs = Procs(tmp_path / "logs")
    try:
        procs.module("seg1", "segment_agent", "--index", "1", "--connect", f"tcp/127.0.0.1:{free_port()}")
        assert procs.wait_log("seg1", "no sense from the plant within 10 s", timeout=40), procs.log("seg1")
        assert procs.procs["seg1"].poll() is None  # it keeps waiting for a plant
    finally:
        procs.stop_all()
