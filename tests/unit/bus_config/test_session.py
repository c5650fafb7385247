"""Profiles and session settings (bus_config/transport/session.py, router.py): the zenoh configuration a process
would open, built and checked without opening it.  Sessions over real zenoh are tests/system/test_bus.py."""

from __future__ import annotations

import argparse
import json
import os
import random
import socket
from pathlib import Path

import pytest
import zenoh

from bus_config import defaults as D
from bus_config.node.args import ProcessArgumentParser
from bus_config.transport.session import (
    LISTEN_PORTS_FROM,
    PORT_TRIES,
    add_bus_arguments,
    build_config,
    ephemeral_range,
    free_port,
    listen_candidates,
    on_loopback,
    profile_path,
    profile_user,
    restore_runtime,
    split_endpoints,
    strip_rust_location,
    use_default_runtime,
)


@pytest.fixture(autouse=True)
def no_bus_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("CONCORD_PROFILE", "CONCORD_LISTEN", "CONCORD_CONNECT", "CONCORD_ROBOT", "CONCORD_REPAIR"):
        monkeypatch.delenv(var, raising=False)


def setting(config: object, path: str) -> object:
    return json.loads(config.get_json(path))  # type: ignore[attr-defined]


def test_the_built_in_profiles() -> None:
    cfg = build_config("peer", listen=[], connect=[])
    assert setting(cfg, "mode") == "peer"
    assert setting(cfg, "scouting/multicast/enabled") is False  # peers on loopback find each other by gossip
    assert setting(cfg, "scouting/gossip/enabled") is True
    assert setting(build_config("router", listen=["tcp/127.0.0.1:1"]), "mode") == "router"
    client = build_config("client", connect=["tcp/127.0.0.1:7447"])
    assert setting(client, "mode") == "client" and setting(client, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert profile_path(None) == profile_path("peer")  # the default


def test_a_peer_of_a_bus_on_this_machine_listens_on_loopback_only() -> None:
    """A peer given no listen endpoint that connects only to this machine listens on 127.0.0.1 (zenoh's default
    listener, tcp/[::]:0, takes connections from any host, and gossip hands it to every other peer); one that
    connects to another host, a client, or one given its own listener keeps what it has."""
    for connect in (["tcp/127.0.0.1:7447"], ["tcp/[::1]:7447"], ["tcp/localhost:7447"],
                    ["unixsock-stream//tmp/x/plant.sock"]):
        assert setting(build_config("peer", connect=connect), "listen/endpoints") == [D.LOOPBACK_LISTEN], connect
    zenohs = setting(build_config("peer"), "listen/endpoints")  # zenoh's own default (no connect: a lone peer)
    assert zenohs != [D.LOOPBACK_LISTEN]
    assert setting(build_config("peer", connect=["tcp/10.0.0.5:7447"]), "listen/endpoints") == zenohs
    assert setting(build_config("peer", connect=["tcp/127.0.0.1:1", "tcp/10.0.0.5:2"]), "listen/endpoints") == zenohs
    assert setting(build_config("peer", listen=["tcp/0.0.0.0:7000"], connect=["tcp/127.0.0.1:1"]),
                   "listen/endpoints") == ["tcp/0.0.0.0:7000"]
    client = setting(build_config("client", connect=["tcp/127.0.0.1:7447"]), "listen/endpoints")
    assert client != [D.LOOPBACK_LISTEN]
    assert on_loopback("tls/127.0.0.1:7447") and not on_loopback("tcp/192.0.2.2:7447")


def test_settings_from_the_environment(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    assert add_bus_arguments(argparse.ArgumentParser()).parse_args([]).robot == D.ROBOT
    monkeypatch.setenv("CONCORD_PROFILE", "client")
    monkeypatch.setenv("CONCORD_CONNECT", "tcp/127.0.0.1:7001, tcp/127.0.0.1:7002")
    monkeypatch.setenv("CONCORD_LISTEN", "tcp/127.0.0.1:7009")
    monkeypatch.setenv("CONCORD_ROBOT", "r7")
    cfg = build_config()
    assert setting(cfg, "mode") == "client"
    assert setting(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert setting(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7009"]
    assert setting(build_config(connect=["tcp/127.0.0.1:7003"]), "connect/endpoints") == ["tcp/127.0.0.1:7003"]
    parser = add_bus_arguments(argparse.ArgumentParser())
    args = parser.parse_args(["--listen", "tcp/127.0.0.1:7003", "--connect", "tcp/127.0.0.1:7004,tcp/127.0.0.1:7005"])
    assert (args.profile, args.robot) == ("client", "r7")
    assert args.connect == [["tcp/127.0.0.1:7004", "tcp/127.0.0.1:7005"]]
    monkeypatch.setenv("CONCORD_ROBOT", "bad/robot")  # refused as a process refuses it: one line, exit 2
    with pytest.raises(SystemExit) as stop:
        add_bus_arguments(ProcessArgumentParser(prog="node")).parse_args([])
    err = capsys.readouterr().err
    assert stop.value.code == D.EXIT_BAD_INPUT and err.count("\n") == 1 and "CONCORD_ROBOT='bad/robot'" in err, err
    monkeypatch.setenv("CONCORD_CONNECT", "127.0.0.1:7001")
    with pytest.raises(ValueError, match="CONCORD_CONNECT \\(environment\\): bad zenoh endpoint"):
        build_config()


def test_bad_profiles(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown zenoh profile 'bogus'"):
        build_config("bogus")
    with pytest.raises(ValueError, match="not found"):
        build_config(str(tmp_path / "missing.json5"))
    with pytest.raises(ValueError, match="a directory"):
        build_config(str(tmp_path))
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'nonsense' }")
    with pytest.raises(ValueError, match=r"bad zenoh profile .*nonsense") as info:
        build_config(str(bad))
    assert "\n" not in str(info.value)
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(ValueError, match="bad zenoh profile") as info:
        build_config(str(broken))
    assert "\n" not in str(info.value)
    with pytest.raises(ValueError, match="connect endpoint"):
        build_config("client", connect=[])
    with pytest.raises(ValueError, match="bad zenoh setting"):
        build_config("peer", listen=[], connect=[], extra={"transport/link/tx/lease": "not a number"})


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:70000", "tcp/host:port",
                                      "TCP/127.0.0.1:1", "tcp/ 1"])
def test_bad_endpoints(endpoint: str) -> None:
    with pytest.raises(ValueError, match="bad zenoh endpoint"):
        split_endpoints(endpoint)


def test_good_endpoints() -> None:
    assert split_endpoints(" tcp/127.0.0.1:0 ,,udp/[::1]:65535 ") == ["tcp/127.0.0.1:0", "udp/[::1]:65535"]
    assert split_endpoints(["tcp/a:1,tcp/b:2", "unixsock-stream/tmp/x"]) == ["tcp/a:1", "tcp/b:2",
                                                                              "unixsock-stream/tmp/x"]
    assert split_endpoints("tcp/127.0.0.1:7447#iface=lo") == ["tcp/127.0.0.1:7447#iface=lo"]
    assert split_endpoints(None) == [] and split_endpoints("") == []


def test_a_profile_with_credentials_that_does_not_parse_is_not_quoted(tmp_path: Path) -> None:
    broken = tmp_path / "seg1.json5"
    broken.write_text('{\n  mode: "client",\n  transport: {auth: {usrpwd: {user: "seg1", password: "s3cretpw}}}\n}\n')
    with pytest.raises(ValueError) as info:
        build_config(str(broken), listen=[], connect=["tcp/127.0.0.1:7447"])
    assert "s3cretpw" not in str(info.value) and "holds credentials" in str(info.value)
    assert profile_user(str(broken)) is None
    plain = tmp_path / "plain.json5"
    plain.write_text('{ mode: "peer", oops }\n')
    with pytest.raises(ValueError, match="bad zenoh profile"):
        build_config(str(plain))


def test_rust_locations_are_dropped_from_zenoh_errors() -> None:
    assert strip_rust_location("Can not create a new TCP listener at /root/.cargo/x/y.rs:61.  bound") == \
        "Can not create a new TCP listener bound"


def test_the_router_takes_a_profile_file_from_the_environment_and_says_whether_it_is_secure(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """CONCORD_PROFILE=DIR/router.json5 used to be ignored: the router came up open, and said nothing."""
    from bus_config.transport.router import describe_security, router_profile_from_env
    from bus_config.transport.secure import access_control, dump_profile, router_profile

    assert router_profile_from_env() == "router"
    monkeypatch.setenv("CONCORD_PROFILE", "client")  # compose's setting for everyone else
    assert router_profile_from_env() == "router"
    secure = tmp_path / "router.json5"
    (tmp_path / "dictionary.txt").write_text("seg1:pw\n")
    secure.write_text(dump_profile(router_profile(str(tmp_path / "dictionary.txt"), access_control("arm", 2)), "x"))
    monkeypatch.setenv("CONCORD_PROFILE", str(secure))
    assert router_profile_from_env() == str(secure)
    assert describe_security(build_config(str(secure), listen=[], connect=[])) == \
        "authentication on, access control on"
    assert describe_security(build_config("router", listen=[], connect=[])) == \
        "authentication off, access control off"


def test_qos_is_on_unless_concord_qos_turns_it_off_and_lowlatency_turns_it_off_in_any_case(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CONCORD_QOS", raising=False)
    monkeypatch.delenv("CONCORD_LOWLATENCY", raising=False)
    assert setting(build_config(), "transport/unicast/qos/enabled") is True
    monkeypatch.setenv("CONCORD_QOS", "0")
    assert setting(build_config(), "transport/unicast/qos/enabled") is False
    assert setting(build_config(), "transport/unicast/lowlatency") is False  # QoS off alone
    monkeypatch.setenv("CONCORD_QOS", "1")
    monkeypatch.setenv("CONCORD_LOWLATENCY", "1")
    assert setting(build_config(), "transport/unicast/qos/enabled") is False
    monkeypatch.setenv("CONCORD_QOS", "off")
    with pytest.raises(ValueError, match="CONCORD_QOS='off': use 1 or 0"):
        build_config()


def test_a_run_names_the_bus_switches_its_processes_inherit_and_nothing_else() -> None:
    from concord.launch.launcher import bus_switches

    env = {"CONCORD_QOS": "0", "CONCORD_LOG": "DEBUG", "CONCORD_PROFILE": "client", "ZENOH_RUNTIME": "()",
           "CONCORD_SUBSCRIBE": "", "HOME": "/h"}
    assert bus_switches(env) == {"CONCORD_QOS": "0", "ZENOH_RUNTIME": "()"}  # set, inherited, and a bus switch
    assert bus_switches({}) == {}


def test_a_launched_run_takes_no_bus_setting_from_the_shell(monkeypatch: pytest.MonkeyPatch) -> None:
    """CONCORD_PROFILE=client exported for remote agents broke a local `concord up`; CONCORD_REPAIR bridged."""
    from concord.launch.launcher import child_environment

    for name, value in (("CONCORD_PROFILE", "client"), ("CONCORD_REPAIR", "bridge"), ("CONCORD_LOG", "DEBUG"),
                        ("CONCORD_LISTEN", "tcp/127.0.0.1:1"), ("CONCORD_CONNECT", "tcp/127.0.0.1:2"),
                        ("PATH_KEEP_ME", "1")):
        monkeypatch.setenv(name, value)
    env = child_environment()
    assert not {"CONCORD_PROFILE", "CONCORD_REPAIR", "CONCORD_LISTEN", "CONCORD_CONNECT"} & set(env)
    assert env["CONCORD_LOG"] == "DEBUG" and env["PATH_KEEP_ME"] == "1"


def test_zenoh_runs_on_concord_s_runtime_unless_the_environment_names_another() -> None:
    """One worker thread for all of zenoh's runtimes in a node (docs/bench_loop.md), zenoh's own in the router,
    unless ZENOH_RUNTIME says otherwise; an empty value counts as unset (zenoh cannot parse it).  The value set
    is taken back out once zenoh has read it; one the environment named stays."""
    assert D.ZENOH_RUNTIME.count("handover: app") == 4 and "worker_threads: 1" in D.ZENOH_RUNTIME
    for given in ({}, {"ZENOH_RUNTIME": ""}):
        env = dict(given)
        set_here = use_default_runtime(env)
        assert set_here == D.ZENOH_RUNTIME and env == {"ZENOH_RUNTIME": D.ZENOH_RUNTIME}
        restore_runtime(set_here, env)
        assert env == {}
    env = {}
    assert use_default_runtime(env, runtime=D.ROUTER_ZENOH_RUNTIME) == "()" and env == {"ZENOH_RUNTIME": "()"}
    env = {"ZENOH_RUNTIME": "(app: (worker_threads: 2))", "HOME": "/h"}
    assert use_default_runtime(env) is None
    restore_runtime(None, env)
    assert env == {"ZENOH_RUNTIME": "(app: (worker_threads: 2))", "HOME": "/h"}


def test_the_runtime_is_in_the_environment_during_the_first_open_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """open_session sets the node's runtime for zenoh's first open and takes it back out, also when the open
    fails; a later open sets nothing (zenoh read it already); the router opens on zenoh's own."""
    from bus_config.transport import router, session

    seen: list[str | None] = []

    def fake_open(config: object) -> str:
        seen.append(os.environ.get("ZENOH_RUNTIME"))
        if len(seen) == 1:
            raise zenoh.ZError("no route")
        return "session"

    monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    monkeypatch.setattr(session, "_runtime_chosen", False)
    monkeypatch.setattr(session.zenoh, "open", fake_open)
    with pytest.raises(session.BusUnavailableError, match="cannot open the bus"):
        session.open_session("peer", listen=[], connect=[])
    assert seen == [D.ZENOH_RUNTIME] and "ZENOH_RUNTIME" not in os.environ
    assert session.open_session("peer", listen=[], connect=[]) == "session"
    assert seen == [D.ZENOH_RUNTIME, None] and "ZENOH_RUNTIME" not in os.environ

    asked: list[str] = []

    def router_open(*args: object, runtime: str = D.ZENOH_RUNTIME, **kw: object) -> None:
        asked.append(runtime)
        raise ValueError("stop here")

    monkeypatch.setattr(router, "open_session", router_open)
    monkeypatch.setattr(router, "StopFlag", lambda: None)
    assert router.main(["--listen", "tcp/127.0.0.1:7447"]) == 2
    assert asked == [D.ROUTER_ZENOH_RUNTIME] == ["()"]


def test_the_ephemeral_range_is_read_from_the_os_file(tmp_path: Path) -> None:
    good = tmp_path / "range"
    good.write_text("32768\t60999\n")
    assert ephemeral_range(str(good)) == (32768, 60999)
    for bad in ("", "60999 32768", "0 100", "a b"):
        good.write_text(bad)
        assert ephemeral_range(str(good)) is None, bad
    assert ephemeral_range(str(tmp_path / "none")) is None


def test_listen_candidates_lie_below_the_ephemeral_range_and_differ() -> None:
    ports = listen_candidates((32768, 60999), random.Random(7))
    assert len(ports) == PORT_TRIES == len(set(ports))
    assert all(LISTEN_PORTS_FROM <= port < 32768 for port in ports)
    assert listen_candidates(None, random.Random(7)) == []  # not Linux: bind(0) alone
    assert listen_candidates((LISTEN_PORTS_FROM + 10, 60999), random.Random(7)) == []  # no room below it


def test_a_free_port_is_one_no_outgoing_connection_can_take() -> None:
    span = ephemeral_range()
    port = free_port()
    assert 0 < port <= 65535
    if span is not None and span[0] - LISTEN_PORTS_FROM >= PORT_TRIES:
        assert LISTEN_PORTS_FROM <= port < span[0]
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", port))  # it was free


def test_a_unix_socket_endpoint_names_its_process_and_fits_the_os_limit(tmp_path: Path) -> None:
    from bus_config.transport.session import UNIX_PATH_MAX, socket_dir, unix_endpoint

    made = socket_dir(str(tmp_path))
    try:
        assert made.is_dir() and oct(made.stat().st_mode & 0o777) == "0o700"  # the run's own
        assert made.name.startswith(f"concord-{os.getpid()}-")
        assert unix_endpoint(made, "seg12") == f"unixsock-stream/{made}/seg12.sock"
        assert split_endpoints(unix_endpoint(made, "plant")) == [unix_endpoint(made, "plant")]
    finally:
        made.rmdir()
    deep = "d" * (UNIX_PATH_MAX - len("/seg1.sock"))
    assert len(unix_endpoint(deep, "seg1")) == len("unixsock-stream/") + UNIX_PATH_MAX  # the longest path taken
    with pytest.raises(ValueError, match="longer than 107 bytes"):
        unix_endpoint(deep + "d", "seg1")


def test_listening_tells_a_unix_or_tcp_listener_from_none(tmp_path: Path) -> None:
    from bus_config.transport.session import listening

    path = tmp_path / "p.sock"
    assert not listening(f"unixsock-stream/{path}")  # no file
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.bind(str(path))
        assert not listening(f"unixsock-stream/{path}")  # bound, not listening
        s.listen()
        assert listening(f"unixsock-stream/{path}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        assert not listening(f"tcp/127.0.0.1:{port}")
        s.listen()
        assert listening(f"tcp/127.0.0.1:{port}")
    with pytest.raises(ValueError, match="tcp, tls or unixsock-stream only"):
        listening("udp/127.0.0.1:7447")


def test_a_launch_takes_a_unix_link_on_the_open_peer_bus_only(tmp_path: Path) -> None:
    from concord.launch.launcher import Launch

    assert Launch(run_dir=tmp_path, link="unix").link == "unix"
    for bad in ({"topology": "router"}, {"scheme": "tls"}):
        with pytest.raises(ValueError, match="--link unix is for the open peer bus"):
            Launch(run_dir=tmp_path, link="unix", **bad)
    with pytest.raises(ValueError, match="--link 'pigeon'"):
        Launch(run_dir=tmp_path, link="pigeon")


def test_socket_directories_of_launchers_gone_are_swept_and_nothing_else(tmp_path: Path) -> None:
    """A SIGKILLed launcher leaves its socket directory: the next one removes it, but never one whose launcher
    runs, one holding anything but sockets, or anything named otherwise."""
    from bus_config.transport.session import socket_dir, sweep_socket_dirs

    dead = next(pid for pid in range(4_000_000, 4_100_000) if not Path(f"/proc/{pid}").exists())
    left = tmp_path / f"concord-{dead}-abc123"
    running = tmp_path / f"concord-{os.getpid()}-def456"
    foreign = tmp_path / f"concord-{dead}-ghi789"
    other = tmp_path / "concord-compose-x1"
    for d in (left, running, foreign, other):
        d.mkdir()
        (d / "seg1.sock").touch()
        (d / "seg1.sock.lock").touch()
    (foreign / "notes.txt").write_text("not a socket")
    assert sweep_socket_dirs(tmp_path) == [left]
    assert not left.exists() and running.exists() and (foreign / "notes.txt").exists() and other.exists()
    again = tmp_path / f"concord-{dead}-jkl012"
    again.mkdir()
    made = socket_dir(str(tmp_path))  # a new launcher sweeps first
    assert not again.exists() and made.exists()


@pytest.mark.parametrize("flag", ["--connect", "--listen"])
@pytest.mark.parametrize("value", ["", " , "])
def test_an_endpoint_flag_given_empty_is_refused(flag: str, value: str, capsys: pytest.CaptureFixture[str]) -> None:
    """``--connect ''`` left a process on a bus of its own, waiting for nobody; the variable empty is unset."""
    import argparse

    from bus_config.transport.session import add_bus_arguments

    parser = add_bus_arguments(argparse.ArgumentParser(prog="p"))
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args([flag, value])
    assert exit_.value.code == 2 and "expected a zenoh endpoint" in capsys.readouterr().err
