"""A run's configuration beyond its scenario, in process: fault specs, and the secure bus's identities, access
control and credential files (docs/secure.md).  What needs openssl or a router: tests/system/test_secure.py."""

from __future__ import annotations

import json
import shutil
import stat
from collections.abc import Callable
from pathlib import Path

import pytest

from bus_config import defaults as D
from bus_config.transport.secure import access_control, grants, identities, load_creds, router_profile, write_creds
from concord.cli.main import main as concord_main
from concord.config import ConfigError
from concord.faults.inject import Injector, parse_fault, parse_faults
from segment_agent.process import main as agent_main

ROOT = Path(__file__).resolve().parents[3]


def run(entry: Callable[[list[str]], int | None], argv: list[str], capsys: pytest.CaptureFixture[str]):
    capsys.readouterr()
    try:
        code = entry(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ----------------------------------------------------------------------------- fault specs


def test_fault_specs_parse() -> None:
    f = parse_fault("delay:seg3=50ms@5s+10s", 5)
    assert (f.action, f.segment, f.amount, f.at, f.duration, f.wall) == ("delay", 3, 0.05, 5.0, 10.0, False)
    assert not f.duration_wall
    assert parse_fault("stop:leader@2sw+1s").wall
    frozen = parse_fault("stop:seg3@3s+2sw", 5)
    assert (frozen.wall, frozen.duration, frozen.duration_wall) == (False, 2.0, True)
    assert parse_fault("stop:plant@3s+500msw").duration_wall
    assert parse_fault("kill:leader@1s").segment == 0 and parse_fault("restart:seg12@9s").segment == 12


@pytest.mark.parametrize("bad", [
    "kill:seg9@1s", "explode:seg1@1s", "stop:seg1@1s", "delay:seg1@1s+1s", "kill:seg1", "restart:plant@1s",
    "kill:robot@1s",
    "kill:seg3@1s+2s", "term:seg3@1s+2s", "restart:seg3@1s+2s",  # a duration means nothing there
    "kill:seg3@5", "stop:seg3@5s+2",  # times need a unit
    "stop:plant@3s+2s",  # sim time stops with the plant: its SIGCONT would never come
    "restart:recorder@1s", "delay:seg0=1ms@1s+1s",
])
def test_fault_specs_that_cannot_happen_are_refused(bad: str) -> None:
    with pytest.raises(ConfigError, match="fault"):
        parse_fault(bad, 5)


@pytest.mark.parametrize(("bad", "words"), [
    ("stop:seg3@3s+-2s", "negative"), ("delay:seg3=-50ms@1s+1s", "negative"), ("kill:seg3@-1s", "negative"),
    ("stop:seg3@3s+0s", "no duration"), ("delay:recorder=20ms@1s+1s", "recorder publishes nothing"),
    ("kill:seg9@1s", "no segment 9"), ("explode:seg1@1s", "unknown action"),
])
def test_a_refused_fault_spec_says_what_is_wrong(bad: str, words: str) -> None:
    """Found by a walk through the faults: each of these says what is wrong, not just the grammar."""
    with pytest.raises(ConfigError, match=words):
        parse_fault(bad, 5)


def test_a_fault_named_as_the_docs_speak_of_it_gets_the_spec_that_does_it() -> None:
    """The README speaks of freezing a process, the action is stop: the refusal gives the spec to use, and
    that spec is one the parser takes."""
    with pytest.raises(ConfigError) as info:
        parse_fault("freeze:seg3@3s+1s", 5)
    said = str(info.value)
    assert said.endswith("; freeze is stop here: stop:seg3@3s+1s"), said
    assert parse_fault(said.rsplit(": ", 1)[1], 5).action == "stop"


@pytest.mark.parametrize(("bad", "words"), [
    ("delay:seg3=0ms@1s+1s", "the delay's amount must be > 0, got 0ms"),
    ("delay:seg3=0.0s@1s+1s", "the delay's amount must be > 0, got 0.0s"),
    ("kill:seg3@1e400s", "the time 1e400s is not a finite number of seconds"),
    (f"kill:seg3@1{'0' * 400}s", "the time 1000000000000000000000000000000000000... is not a finite"),
    ("stop:seg3@1s+1e400sw", "the duration 1e400sw is not a finite number of seconds"),
    ("delay:seg3=1e9ms@1s+1s", "the delay's amount 1e9ms is beyond its limit: it must be below 3600 s"),
    ("delay:seg3=3600s@1s+1s", "the delay's amount 3600s is beyond its limit"),  # what a process refuses
])
def test_a_fault_specs_bad_number_is_named(bad: str, words: str) -> None:
    """Found by a walk: a zero delay was 'needs an amount', and an exponent or an infinite time only the grammar."""
    with pytest.raises(ConfigError) as info:
        parse_fault(bad, 5)
    assert words in str(info.value) and "expected ACTION" not in str(info.value), str(info.value)


def test_fault_numbers_may_have_an_exponent() -> None:
    f = parse_fault("delay:seg3=5e1ms@1e1s+2.5e0s", 5)
    assert (f.amount, f.at, f.duration) == (0.05, 10.0, 2.5)
    assert parse_fault("delay:seg3=3599s@1s+1s", 5).amount == 3599.0  # just inside the limit


def test_a_fault_after_the_run_is_refused_unless_it_is_in_wall_time() -> None:
    with pytest.raises(ConfigError, match="at 30 s of sim time, but the run ends at 8 s"):
        parse_faults(["kill:seg2@1s", "kill:seg3@30s"], 5, duration=8.0)
    assert len(parse_faults(["kill:seg3@30sw"], 5, duration=8.0)) == 1  # wall time: it may still come


# ----------------------------------------------------------------------------- the secure bus's configuration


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
    assert set(g["operator"].sub) == {f"{p}/tip", f"{p}/leader/term", f"{p}/event"}  # the launcher's progress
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
    text = (ROOT / "bus_config" / "transport" / "profiles" / "secure-router.json5").read_text()
    shipped = json.loads("".join(ln for ln in text.splitlines(keepends=True) if not ln.lstrip().startswith("//")))
    assert shipped["access_control"] == access_control("arm", 5)
    assert shipped["transport"]["auth"]["usrpwd"]["dictionary_file"] == "dictionary.txt"
    assert shipped == router_profile("dictionary.txt", access_control("arm", 5))  # the whole profile, as written


def test_creds_command_writes_private_files_and_prints_no_password(tmp_path: Path, capsys) -> None:
    out = tmp_path / "creds"
    code, stdout, stderr = run(concord_main, ["creds", "--segments", "3", "--out", str(out), "--json"], capsys)
    assert code == 0, stderr
    info = json.loads(stdout.strip().splitlines()[-1])
    assert set(info["profiles"]) == {"seg1", "seg2", "seg3", "plant", "leader", "recorder", "viewer", "operator"}
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for path in out.rglob("*"):
        assert stat.S_IMODE(path.stat().st_mode) == (0o700 if path.is_dir() else 0o600), path
    passwords = [line.split(":", 1)[1] for line in (out / "dictionary.txt").read_text().splitlines()]
    assert len(passwords) == 8 and len(set(passwords)) == 8 and all(len(pw) >= 32 for pw in passwords)
    assert not [pw for pw in passwords if pw in stdout or pw in stderr]
    code, _out, stderr = run(concord_main, ["creds", "--segments", "3", "--out", str(out)], capsys)
    assert code == 2 and "not empty" in one_line(stderr)
    code, _out, stderr = run(concord_main, ["creds", "--segments", "0", "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "--segments" in one_line(stderr) and not (tmp_path / "x").exists()


@pytest.mark.parametrize(("argv", "words"), [
    (["--tls", "--tls-host", ""], "--tls-host: '' is not a host name"),
    (["--tls", "--tls-host", "a b"], "--tls-host: 'a b' is not a host name"),
    (["--tls-host", "router.example"], "--tls-host: only with --tls"),
])
def test_creds_refuses_bad_tls_hosts_before_writing(tmp_path: Path, capsys, argv: list[str], words: str) -> None:
    out = tmp_path / "creds"
    code, _out, stderr = run(concord_main, ["creds", "--segments", "2", "--out", str(out), *argv], capsys)
    assert code == 2 and words in one_line(stderr), stderr
    assert not out.exists()


def test_credentials_that_were_moved_are_refused_up_front(tmp_path: Path, capsys) -> None:
    """The profiles name their files by absolute path: a copied directory's router read the original's
    dictionary, and every client timed out after 10 s. load_creds now names the stray path."""
    write_creds(tmp_path / "a", "arm", 2)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    with pytest.raises(ValueError, match=r"router.json5 names .*/a/dictionary.txt, outside this directory"):
        load_creds(tmp_path / "b")
    assert load_creds(tmp_path / "a").segments == 2
    code, _out, stderr = run(concord_main, ["up", "--creds", str(tmp_path / "b"), "--segments", "2", "--duration",
                                            "0.1", "--run-dir", str(tmp_path / "run")], capsys)
    assert code == 2 and "outside this directory" in one_line(stderr)
    assert not (tmp_path / "run").exists()  # refused before anything ran


def test_a_damaged_profile_in_creds_is_bad_input_up_front(tmp_path: Path, capsys) -> None:
    """A client profile or the router's that zenoh cannot read is named at once, exit 2 (an agent used to
    die at its start while the run went on without it, 'converged', exit 0)."""
    write_creds(tmp_path / "c", "arm", 3)
    seg2 = tmp_path / "c" / "seg2.json5"
    seg2.write_text(seg2.read_text()[:100])
    with pytest.raises(ValueError, match=r"bad zenoh profile .*seg2.json5"):
        load_creds(tmp_path / "c")
    code, _out, stderr = run(concord_main, ["up", "--creds", str(tmp_path / "c"), "--segments", "3", "--duration",
                                            "0.1", "--run-dir", str(tmp_path / "run")], capsys)
    assert code == 2 and "seg2.json5" in one_line(stderr)
    assert not (tmp_path / "run").exists()
    (tmp_path / "c" / "router.json5").write_text("")
    with pytest.raises(ValueError, match=r"bad zenoh profile .*router.json5"):
        load_creds(tmp_path / "c")


def test_up_secure_with_given_creds_checks_them(tmp_path: Path, capsys) -> None:
    creds = write_creds(tmp_path / "c", "arm", 2)
    code, _out, stderr = run(concord_main, ["up", "--segments", "3", "--secure", "--creds", str(creds.directory),
                                            "--duration", "1", "--run-dir", str(tmp_path / "r")], capsys)
    assert code == 2 and "--creds" in one_line(stderr) and "2 segment" in stderr
    code, _out, stderr = run(concord_main, ["up", "--segments", "2", "--robot", "leg", "--creds",
                                            str(creds.directory), "--duration", "1", "--run-dir",
                                            str(tmp_path / "r2")], capsys)
    assert code == 2 and "robot" in one_line(stderr)
    assert load_creds(creds.directory).segments == 2
    assert not (tmp_path / "r").exists() and not (tmp_path / "r2").exists()


def test_an_agent_on_the_secure_bus_takes_its_index_from_its_credentials_not_a_claim(tmp_path: Path,
                                                                                      capsys) -> None:
    """``--index auto`` with a profile that logs in is refused before any bus is opened."""
    creds = write_creds(tmp_path / "c", "arm", 3)
    code, _out, stderr = run(agent_main, ["--index", "auto", "--profile", str(creds.profile("seg3"))], capsys)
    assert code == 2
    assert one_line(stderr) == ("segment_agent: error: --index auto: on a secure bus an agent's credentials fix "
                                "its index; give --index N")


def test_an_agent_given_another_segments_credentials_is_refused(tmp_path: Path, capsys) -> None:
    """seg2's profile with --index 3 would be denied every key by the access control: refused up front."""
    creds = write_creds(tmp_path / "c", "arm", 3)
    code, _out, stderr = run(agent_main, ["--index", "3", "--profile", str(creds.profile("seg2"))], capsys)
    assert code == 2
    line = one_line(stderr)
    assert "logs in as seg2" in line and "--index 2" in line


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_a_gain_at_the_integrators_step_bound_is_refused_just_below_it_taken() -> None:
    """Euler's error factor is 1 - K dt: at K dt = 2 (STABLE_STEP["euler"]) it is -1, an oscillation that never
    decays, so the bound is strict; 200 1/s x 0.01 s is 2 exactly in floating point."""
    from bus_config.defaults import STABLE_STEP
    from concord.config import RunConfig, validate

    assert 200.0 * 0.01 == STABLE_STEP["euler"]
    with pytest.raises(ConfigError) as info:
        validate(RunConfig(gain=200.0, dt=0.01, shape="free"))
    assert info.value.field == "gain and dt"
    assert validate(RunConfig(gain=199.9, dt=0.01, shape="free")).gain == 199.9


@pytest.mark.parametrize(("settings", "field", "binds", "gain_helps"), [
    ({"dt": 0.6}, "dt", "lambda_max", False),  # N = 5: lambda_max = 2 + 2 cos(pi/5) = 3.618 binds, not K
    ({"gain": 300.0}, "gain and dt", "gain", True),
    ({"dt": 0.6, "gain": 10.0}, "gain and dt", "gain", False),  # K binds, but lambda_max dt = 2.17 too: no K would do
    ({"mode": "realtime", "time_scale": 300.0}, "rate and time_scale", "lambda_max", False),
    ({"mode": "realtime", "gain": 500.0}, "gain, rate and time_scale", "gain", True),
])
def test_an_unstable_step_is_refused_with_the_step_that_would_do(settings: dict, field: str, binds: str,
                                                                 gain_helps: bool) -> None:
    """The refusal names what binds and the longest stable step, 2 / lambda_max (eq. 33's fastest consensus mode,
    which no gain changes) or 2 / K (eq. 24), rounded to the safe side: every setting it advises is taken, and a
    lower gain is advised only where it alone would do."""
    import math
    import re

    from concord.config import make_config

    cfg = {"segments": 5, "shape": "free", **settings}
    with pytest.raises(ConfigError) as info:
        make_config(None, cfg)  # realtime: dt = time_scale / rate
    text = str(info.value)
    assert info.value.field == field, text
    lam = 2.0 + 2.0 * math.cos(math.pi / 5)
    step = 2.0 / (lam if binds == "lambda_max" else cfg["gain"])
    advised = {name: float(value) for name, value in
               re.findall(r"a (dt|rate|time_scale|gain) (?:above|below) ([0-9.e+-]+)", text)}
    dt = float(re.search(r"times dt = ([0-9.e+-]+) s", text).group(1))  # type: ignore[union-attr]
    below, above = 1.0 - 1e-9, 1.0 + 1e-9  # just inside a figure rounded to the safe side (it may be the bound)
    if cfg.get("mode") == "realtime":
        assert advised["rate"] == pytest.approx(dt * cfg.get("rate", D.RATE) / step, rel=1e-3)
        make_config(None, {**cfg, "rate": advised["rate"] * above})
        make_config(None, {**cfg, "time_scale": advised["time_scale"] * below})
    else:
        assert advised["dt"] == pytest.approx(step, rel=1e-3) and advised["dt"] <= step
        make_config(None, {**cfg, "dt": advised["dt"] * below})
    assert ("gain" in advised) == gain_helps
    if gain_helps:
        assert advised["gain"] == pytest.approx(2.0 / dt, rel=1e-3)
        make_config(None, {**cfg, "gain": advised["gain"] * below})
    else:  # a gain that alone would make K dt stable leaves lambda_max dt as it was: still refused
        with pytest.raises(ConfigError):
            make_config(None, {**cfg, "gain": 0.999 * 2.0 / dt})


def test_advised_figures_are_rounded_to_the_safe_side_at_any_magnitude() -> None:
    """Four digits, never past the value: "below" rounds down, "above" up, from 1e-306 to 1e300 (an exponent
    scaled by hand overflowed at the small end)."""
    import random

    from concord.config import _above, _below

    rng = random.Random(4)
    for x in [1e-306, 5e-324, 1.0, 0.552786404500042, 1e23, 1e300, *(10 ** rng.uniform(-300, 300) for _ in range(500))]:
        low, high = _below(x), _above(x)
        assert low <= x <= high and float(f"{low:.4g}") == low and float(f"{high:.4g}") == high, x


def test_no_rate_is_advised_that_a_rate_cannot_be() -> None:
    """A realtime step that would need a rate at or above the largest a run takes is advised its time_scale only;
    one at or above a distributed run's 1000 Hz says that limit."""
    from concord.config import make_config

    for time_scale, says_rate in ((200.0, False), (199.99, False), (2.0, True)):  # 1000 / 500 Hz needed at K 1000
        with pytest.raises(ConfigError) as info:
            make_config(None, {"mode": "realtime", "rate": 1000.0, "time_scale": time_scale, "gain": 1000.0})
        text = str(info.value)
        assert ("a rate above" in text) == says_rate and "a time_scale below" in text, text
    with pytest.raises(ConfigError) as info:
        make_config(None, {"mode": "realtime", "rate": 100.0, "time_scale": 1.0, "gain": 200.0})  # needs 100 Hz+
    assert "a rate above 100 Hz or" in str(info.value) and "at most 1000 Hz" not in str(info.value)
    with pytest.raises(ConfigError) as info:
        make_config(None, {"mode": "realtime", "rate": 100.0, "time_scale": 10.0, "gain": 200.0})  # 1000 Hz+
    assert "a rate above 1000 Hz (a distributed run: at most 1000 Hz) or" in str(info.value), str(info.value)


def test_a_shape_gain_beyond_the_null_space_rules_step_bound_is_refused() -> None:
    """Continuous shapes decay the junction mismatches at k_s M M^T, an Euler step of them stable for
    dt k_s lambda_max(M M^T) < 2; M M^T of a clamped chain of N is tridiagonal, 1 then 2 on its diagonal, 1
    beside it (its largest eigenvalue computed here by numpy)."""
    import numpy as np

    from concord.config import RunConfig, validate

    n, dt = 5, 0.01
    mmt = np.diag([1.0] + [2.0] * (n - 1)) + np.eye(n, k=1) + np.eye(n, k=-1)
    bound = 2.0 / (dt * float(np.linalg.eigvalsh(mmt).max()))
    with pytest.raises(ConfigError) as info:
        validate(RunConfig(segments=n, dt=dt, shape="continuous", shape_gain=bound * 1.001))
    assert info.value.field == "shape_gain and dt"
    assert validate(RunConfig(segments=n, dt=dt, shape="continuous", shape_gain=bound * 0.999)).shape_gain > 0
    assert validate(RunConfig(segments=n, dt=dt, shape="free", shape_gain=bound * 1.001)).shape == "free"


# ----------------------------------------------------------------------------- found by a mutation campaign
# (concord/faults/inject.py: the fault specs' grammar and the injector's schedule, docs/design.md "Faults")


def test_fault_times_and_durations_in_ms_are_thousandths_of_a_second() -> None:
    assert parse_fault("kill:seg3@500ms", 5).at == 0.5
    f = parse_fault("stop:seg3@250msw+1500ms", 5)
    assert (f.at, f.wall, f.duration, f.duration_wall) == (0.25, True, 1.5, False)


def test_the_last_segment_of_the_robot_is_a_target_the_next_is_not() -> None:
    assert parse_fault("kill:seg5@1s", 5).segment == 5
    with pytest.raises(ConfigError, match="no segment 6 in a robot of 5"):
        parse_fault("kill:seg6@1s", 5)


def test_a_delay_needs_a_duration() -> None:
    with pytest.raises(ConfigError, match="delay needs a duration"):
        parse_fault("delay:seg3=50ms@5s", 5)


def test_only_a_stop_of_the_plant_needs_its_duration_in_wall_time() -> None:
    """The design: "only stop and delay take a duration, and stop:plant needs a wall one"."""
    delayed = parse_fault("delay:plant=50ms@1s+2s", 5)
    assert (delayed.target, delayed.duration, delayed.duration_wall) == ("plant", 2.0, False)
    assert parse_fault("kill:plant@1s", 5).target == "plant"
    assert parse_fault("stop:plant@1s+2sw", 5).duration_wall


@pytest.mark.parametrize("bad", ["kill:seg3=1ms@1s", "stop:seg3=1ms@1s+1s", "restart:seg3=1s@1s"])
def test_only_a_delay_takes_an_amount(bad: str) -> None:
    with pytest.raises(ConfigError, match="only delay takes =AMOUNT"):
        parse_fault(bad, 5)


def test_a_fault_spec_is_kept_without_the_blanks_around_it() -> None:
    assert parse_fault("  kill:seg3@5s \n", 5).spec == "kill:seg3@5s"


def test_a_sim_time_fault_at_the_runs_very_end_is_refused_one_before_it_taken() -> None:
    """parse_faults: a fault timed in sim time *at* or after the end is refused."""
    with pytest.raises(ConfigError, match="the run ends at 8 s"):
        parse_faults(["kill:seg3@8s"], 5, duration=8.0)
    assert [f.at for f in parse_faults(["kill:seg3@7.5s"], 5, duration=8.0)] == [7.5]


def test_catches_reads_the_handled_signals_bit_of_that_signal() -> None:
    """SigCgt's bit n-1 is signal n: a handler on SIGUSR2 (12) is seen, SIGPIPE's (13) default is not."""
    import os
    import signal

    from concord.faults.inject import catches

    old_usr2 = signal.signal(signal.SIGUSR2, lambda signum, frame: None)
    old_pipe = signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    try:
        assert catches(os.getpid(), signal.SIGUSR2)
        assert not catches(os.getpid(), signal.SIGPIPE)
    finally:
        signal.signal(signal.SIGUSR2, old_usr2)
        signal.signal(signal.SIGPIPE, old_pipe)
    assert not catches(0, signal.SIGUSR2)  # no /proc/0/status: no process, no handler


class _Popen:
    def __init__(self, code: int | None) -> None:
        self.code = code

    def poll(self) -> int | None:
        return self.code


class _Child:
    def __init__(self, pid: int, code: int | None = None) -> None:
        self.pid, self.popen = pid, _Popen(code)


class _Launcher:
    """What an Injector uses of a launcher, recording its events; ``on_event`` may act on each."""

    def __init__(self, children: dict[str, _Child], fault_dir: Path) -> None:
        self.children, self.fault_dir = children, fault_dir
        self.events: list[tuple[str, int, dict]] = []
        self.on_event: Callable[[str], None] = lambda kind: None

    def log_event(self, kind: str, segment: int, record: dict) -> None:
        self.events.append((kind, segment, record))
        self.on_event(kind)


def _signals(monkeypatch: pytest.MonkeyPatch) -> list[tuple[int, int]]:
    """os.kill of the injector recorded, never sent."""
    from types import SimpleNamespace

    from concord.faults import inject

    sent: list[tuple[int, int]] = []
    monkeypatch.setattr(inject, "os", SimpleNamespace(kill=lambda pid, sig: sent.append((pid, sig))))
    return sent


def _run_bounded(inj: Injector, limit: float = 10.0) -> None:
    """``inj._run()`` on a thread of its own, stopped after ``limit`` s should it not end by itself: a change that
    keeps a fault from coming due fails the test, not hangs it."""
    import threading

    worker = threading.Thread(target=inj._run, name="injector under test", daemon=True)
    worker.start()
    worker.join(limit)
    if worker.is_alive():
        inj._stop.set()
        worker.join(5.0)
        pytest.fail(f"the injector's loop did not end within {limit} s")


def test_a_fault_is_due_at_its_own_sim_time_and_sim_time_never_goes_back(tmp_path: Path) -> None:
    from concord.faults.inject import Injector

    faults = [parse_fault("kill:seg3@1s", 5), parse_fault("kill:seg2@3600sw", 5)]
    inj = Injector(_Launcher({}, tmp_path), faults, dt=0.5)

    def due() -> list[str]:
        return [f.spec for when, clock, _, f in inj._pending if inj._due(when, clock)]

    assert due() == []  # no tip yet
    inj.on_tip(2)  # 2 x 0.5 s: exactly the first fault's time
    assert inj.sim_time == 1.0
    assert due() == ["kill:seg3@1s"]  # the wall fault is an hour from the first tip, whatever the sim time
    inj.on_tip(10_000)
    inj.on_tip(1)  # a late tip does not take sim time back
    assert inj.sim_time == 5000.0
    assert due() == ["kill:seg3@1s"]


def test_a_sim_duration_runs_from_when_the_fault_began_not_from_its_spec(tmp_path: Path) -> None:
    import time

    from concord.faults.inject import Injector

    sim, wall = parse_fault("stop:seg3@1s+2s", 5), parse_fault("stop:seg3@1s+2sw", 5)
    inj = Injector(_Launcher({}, tmp_path), [sim, wall], dt=0.5)
    inj.on_tip(10)  # it begins late, at 5 s of sim time
    assert inj._end_of(sim) == (7.0, "sim")
    before = time.monotonic()
    end, clock = inj._end_of(wall)
    assert clock == "mono" and before + 2.0 <= end <= time.monotonic() + 2.0


def test_a_stop_is_sent_then_continued_once_and_nothing_is_left_over(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import signal

    from concord.faults.inject import Injector

    sent = _signals(monkeypatch)
    launcher = _Launcher({"seg3": _Child(4242)}, tmp_path)
    inj = Injector(launcher, [parse_fault("stop:seg3@1s+1msw", 5)], dt=0.5)  # its end a millisecond later

    def end_the_run(kind: str) -> None:
        if kind != "fault" or len(launcher.events) > 2:
            inj._stop.set()  # after its end, or should a start come again

    launcher.on_event = end_the_run
    inj.on_tip(4)  # 2 s: past its start
    _run_bounded(inj)
    assert sent == [(4242, signal.SIGSTOP), (4242, signal.SIGCONT)]
    assert [(kind, r["phase"]) for kind, _, r in launcher.events] == [("fault", "start"), ("fault_end", "end")]
    assert inj._pending == [] and inj.unfired == []


def test_a_stop_that_began_is_not_reported_unfired_though_the_run_ended_before_its_end(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """unfired: faults that did not happen (their time never came, or their target was gone)."""
    from concord.faults.inject import Injector

    _signals(monkeypatch)
    launcher = _Launcher({"seg3": _Child(4242)}, tmp_path)
    late = parse_fault("kill:seg2@100s", 5)
    inj = Injector(launcher, [parse_fault("stop:seg3@1s+2s", 5), late], dt=0.5)
    launcher.on_event = lambda kind: inj._stop.set()  # the run ends right after the stop began
    inj.on_tip(4)  # 2 s: past its start
    _run_bounded(inj)
    assert [(kind, r["phase"]) for kind, _, r in launcher.events] == [("fault", "start")]
    assert inj.unfired == [{"spec": late.spec, "phase": "start", "reason": "the run ended first"}]


def test_the_end_of_a_stop_on_a_process_gone_meanwhile_sends_nothing(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from concord.faults.inject import Injector

    sent = _signals(monkeypatch)
    launcher = _Launcher({"seg3": _Child(4242, code=-9)}, tmp_path)  # it exited: its pid may be another's now
    fault = parse_fault("stop:seg3@1s+2s", 5)
    inj = Injector(launcher, [fault], dt=0.5)
    inj._fire(fault, "end")
    assert sent == [] and inj.fired == [] and launcher.events == []
