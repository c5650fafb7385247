"""Hostile input to every node core: the segment agent, the plant, the tip leader and the recorder, each fed
random and mutated payloads directly (``core.on_message(key, payload, now)``, tests/support/fuzzing.py).

The properties:

* no exception escapes a core (a decoder raises only ``BadMessage``: tests/unit/bus_config/test_codec.py);
* whatever a core publishes decodes as valid: no NaN or infinity leaves it;
* the plant's state stays finite and its frames orthonormal whatever commands arrive;
* no poisoning: after a burst of hostile messages genuine rounds are served again (a forged far-future
  tick, a huge stage or an out-of-order neighbour cannot stall a core for good);
* a core's subscriptions stay bounded.

``tests/fuzz_atheris.py`` drives the same cores coverage-guided (run by tests/system/test_atheris.py).
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest
from fuzzing import Driver, HypothesisSource, hostile, valid
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bus_config import defaults as D
from bus_config.wire import codec
from bus_config.wire.keys import Keys
from plant.core import PlantCore, PlantSettings
from plant.kinematics import initial_state
from recorder.core import RecorderCore
from segment_agent.core import AgentCore
from tip_leader.core import LeaderCore

LOG = logging.getLogger("fuzz")
LOG.setLevel(logging.CRITICAL)  # rejections are counted; their log lines would only slow the examples down
K = Keys("arm")
N = 3
FUZZ = settings(max_examples=30, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
EPS = float(np.finfo(float).eps)


# ======================================================================= segment agent


def agent(i: int) -> Driver:
    return Driver(AgentCore(i, "lockstep", log=LOG))


def agent_round(d: Driver, i: int, tick: int, after: float = 0.0) -> None:
    """One genuine lockstep round of agent i: its sense, its neighbours' states, the term at the end."""
    d.message(K.sense(i), valid("sense", tick=tick, index=i, n=N), after)
    for j in (i - 1, i + 1):
        if 1 <= j <= N:
            d.message(K.state(j), valid("state", tick=tick, index=j, n=N))
    if i == N:
        d.message(K.term(), valid("term", tick=tick, index=i, n=N))


#: genuine rounds after a hostile burst, GAP s apart: a source a forged tick stalled resyncs after RESYNC_AFTER s,
#: so the last 10 of them must all be served
GAP = 0.5
ROUNDS = range(11, 11 + math.ceil(D.RESYNC_AFTER / GAP) + 1 + 10)


def served(d: Driver, kind: str, rounds: range, play: Any) -> list[int]:
    """The rounds of ``rounds`` answered with a ``kind`` of their own tick."""
    out = []
    for tick in rounds:
        before = len(d.published)
        play(tick)
        mine = [m.tick for k, m in d.decoded()[before:] if k == kind]
        if tick in mine:
            out.append(tick)
    return out


@pytest.mark.parametrize("i", [1, 2, 3])
@given(data=st.data())
@FUZZ
def test_agent_survives_hostile_input_and_is_not_poisoned(i: int, data: st.DataObject) -> None:
    d = agent(i)
    agent_round(d, i, 10)
    assert [m.tick for m in d.sent("cmd")] == [10]
    src = HypothesisSource(data)
    targets = [("sense", K.sense(i), i), ("state", K.state(min(i + 1, N + 1)), min(i + 1, N + 1)),
               ("state", K.state(max(i - 1, 1)), max(i - 1, 1)), ("term", K.term(), N)]
    for _ in range(data.draw(st.integers(1, 12))):
        kind, key, idx = data.draw(st.sampled_from(targets))
        base = valid(kind, tick=data.draw(st.sampled_from([10, 11, 12])), index=idx, n=N)
        d.message(key, hostile(src, kind, base, tick=11, n=N))  # nothing may escape
    d.decoded()  # everything published so far is valid
    rounds = served(d, "cmd", ROUNDS, lambda tick: agent_round(d, i, tick, after=GAP))
    assert rounds[-10:] == list(ROUNDS[-10:]), rounds
    d.decoded()
    assert len(d.subscriptions) == len(set(d.subscriptions)) <= 2 + D.MAX_NEIGHBOURS  # each key once, bounded


def test_agent_rejects_far_future_ticks_and_holds_still_when_its_law_overflows() -> None:
    d = agent(3)
    core = d.core
    agent_round(d, 3, 10)
    d.message(K.sense(3), valid("sense", tick=10 + 10**6, index=3))
    d.message(K.state(2), valid("state", tick=10 + 10**6, index=2))
    d.message(K.term(), valid("term", tick=2**63, index=3))
    assert core.rejects.by_reason == {"future": 3}
    agent_round(d, 3, 11)
    assert [m.tick for m in d.sent("cmd")] == [10, 11]
    # a neighbour state so large that the law would overflow is no chord of any robot: refused, and the round
    # waits for the genuine one
    d.message(K.sense(3), valid("sense", tick=12, index=3))
    d.message(K.state(2), valid("state", tick=12, index=2, p=[1.7e308, 1.7e308, 0.0]))
    d.message(K.term(), valid("term", tick=12, index=3))
    assert core.rejects.by_reason["range"] == 1 and d.sent("cmd")[-1].tick == 11
    d.message(K.state(2), valid("state", tick=12, index=2))
    last = d.sent("cmd")[-1]
    assert last.tick == 12 and all(map(math.isfinite, [*last.v, *last.omega]))
    agent_round(d, 3, 13)
    assert d.sent("cmd")[-1].tick == 13 and any(d.sent("cmd")[-1].v)  # the next round is a real command


@pytest.mark.parametrize("forged", [(11, 3), (11, 1), (12, 0)])
def test_a_forged_lockstep_round_ahead_takes_only_its_own_place(forged: tuple[int, int]) -> None:
    """Lockstep: a neighbour's state and the term of a round ahead that the run does not have (a stage past
    Euler's one, a tick past the next) come first; the genuine rounds before it are still taken, so every round
    is answered at once, with its own command."""
    d = agent(3)
    agent_round(d, 3, 10)
    tick, stage = forged
    d.message(K.state(2), valid("state", tick=tick, stage=stage, index=2, n=N))
    d.message(K.term(), valid("term", tick=tick, stage=stage, index=3, n=N))
    for k in (11, 12):
        agent_round(d, 3, k)
        assert d.sent("cmd")[-1].tick == k
    assert [m.tick for m in d.sent("cmd")] == [10, 11, 12]
    assert d.core.rejects.total == 0 or forged == (12, 0)  # 12/0 ahead of round 10 by two: refused as future

@pytest.mark.parametrize("who", ["agent", "leader"])
def test_a_forged_tick_inside_the_window_stalls_a_core_only_until_it_resyncs(who: str) -> None:
    """A forged plant message MAX_AHEAD ticks ahead is accepted (inside the window), so the genuine ticks after
    it look stale; once RESYNC_AFTER s pass without an accepted one, the next genuine round is served."""
    d, kind, key = (agent(2), "cmd", K.sense(2)) if who == "agent" else (leader(), "term", K.tip())
    plant_kind = "sense" if who == "agent" else "tip"
    d.message(key, valid(plant_kind, tick=10, index=2))  # the first round: the plant's ticks start at 10
    d.message(key, valid(plant_kind, tick=10 + D.MAX_AHEAD, index=2))  # forged

    def play(tick: int) -> None:
        if who == "agent":
            agent_round(d, 2, tick, after=GAP)
        else:
            d.message(K.tip(), valid("tip", tick=tick), GAP)

    rounds = served(d, kind, ROUNDS, play)
    stalled = math.floor(D.RESYNC_AFTER / GAP)  # rounds at most RESYNC_AFTER s after the forged one
    assert rounds == list(ROUNDS[stalled:])
    assert d.core.rejects.by_reason["stale"] >= stalled


def test_agent_stages_beyond_rk4_and_stale_rounds_are_refused() -> None:
    d = agent(2)
    agent_round(d, 2, 10)
    d.message(K.sense(2), valid("sense", tick=11, stage=D.MAX_STAGE + 1, index=2))
    d.message(K.sense(2), valid("sense", tick=9, index=2))
    d.message(K.state(1), valid("state", tick=12, index=1))  # two rounds ahead of this agent's own
    assert d.core.rejects.by_reason == {"range": 1, "stale": 1, "future": 1}
    agent_round(d, 2, 11)
    assert [m.tick for m in d.sent("cmd")] == [10, 11]


def test_agent_listens_to_no_more_than_max_neighbours() -> None:
    """Senses naming ever new neighbours (bridging across gaps) cannot grow the subscriptions without bound."""
    d = agent(2)
    for tick in range(2 * D.MAX_NEIGHBOURS):
        nxt = 3 + tick  # a new successor every round
        d.message(K.sense(2), codec.encode_sense(tick, 0, 2, 0.0, [0.9, 0.2, 0.0], np.eye(3), True, True,
                                                 False, 1, nxt), 0.01)
    states = [key for key in d.subscriptions if key.endswith("/state")]
    assert len(states) == D.MAX_NEIGHBOURS and len(set(states)) == len(states)
    assert d.core.rejects.by_reason["index"] == 2 * D.MAX_NEIGHBOURS - (D.MAX_NEIGHBOURS - 1)


# ======================================================================= tip leader


def leader() -> Driver:
    return Driver(LeaderCore(np.array([[-1.5, 2.0, 0.0]]), D.GAIN, D.GAMMA, log=LOG))


@given(data=st.data())
@FUZZ
def test_leader_survives_hostile_input_and_is_not_poisoned(data: st.DataObject) -> None:
    d = leader()
    d.message(K.tip(), valid("tip", tick=10))
    src = HypothesisSource(data)
    for _ in range(data.draw(st.integers(1, 12))):
        kind = data.draw(st.sampled_from(["tip", "tip", "target"]))
        base = valid(kind, tick=data.draw(st.sampled_from([10, 11])), index=3,
                     points=[[-1.5, 2.0, 0.0], [1.0, 2.0, 0.0]])
        d.message(K.tip() if kind == "tip" else K.target(), hostile(src, kind, base, tick=11))
        if data.draw(st.booleans()):
            d.timer()  # a term re-send
    d.decoded()
    rounds = served(d, "term", ROUNDS, lambda tick: d.message(K.tip(), valid("tip", tick=tick), GAP))
    assert rounds[-10:] == list(ROUNDS[-10:]), rounds
    d.decoded()
    assert d.subscriptions == [K.tip(), K.target()]


def test_leader_rejects_a_tip_beyond_any_robots_reach_and_answers_the_genuine_one() -> None:
    """A tip past a target's reach and every segment (whose term could overflow) is refused before it changes the
    leader: the genuine tip of the same tick is then answered, not taken for a duplicate."""
    d = leader()
    d.message(K.tip(), valid("tip", tick=10, tip=[1e300, 1e300, 0.0]))
    d.message(K.tip(), valid("tip", tick=10, tip=[1.7e308, -1.7e308, 1.7e308]))
    assert d.core.rejects.by_reason == {"range": 2} and d.sent("term") == []
    d.message(K.tip(), valid("tip", tick=10))
    assert [t.tick for t in d.sent("term")] == [10]


def test_leader_refuses_bad_targets_and_keeps_its_waypoints() -> None:
    d = leader()
    before = d.core.switcher.waypoints.copy()
    for raw in (codec.encode_target([[math.nan, 0, 0]]), codec.encode_target([[1e12, 0, 0]]), b"\xff"):
        d.message(K.target(), raw)
    assert np.array_equal(d.core.switcher.waypoints, before)
    assert d.core.rejects.total == 3
    d.message(K.target(), codec.encode_target([[0.0, 3.0, 0.0]], 0.5))
    assert d.core.switcher.waypoints.tolist() == [[0.0, 3.0, 0.0]] and d.core.switcher.gamma == 0.5


# ======================================================================= plant


def plant(mode: str = "lockstep", duration: float = 0.2) -> Driver:
    s = PlantSettings(segments=N, mode=mode, duration=duration, cmd_timeout=0.05, start_timeout=60.0)
    d = Driver(PlantCore(s, log=LOG))
    for i in range(1, N + 1):
        d.liveliness(K.alive(i), True)
    d.liveliness(K.leader_alive(), True)  # everyone is up: the run starts
    return d


def run_lockstep(d: Driver, respond: Any, limit: int = 100_000) -> None:
    """Answer every sense the plant publishes with ``respond(sense)`` (``(key, payload)`` pairs) until its run
    is over; a round nobody answers times out on the plant's own timer."""
    seen = 0
    for _ in range(limit):
        if d.core.done:
            return
        if seen == len(d.published):
            d.timer()
            continue
        key, payload = d.published[seen]
        seen += 1
        if key.endswith("/sense"):
            msg = codec.decode("sense", payload)
            if not msg.final:
                for k, raw in respond(msg):
                    d.message(k, raw)
    raise AssertionError("the plant's run did not end")


def orthonormality_error(R: np.ndarray) -> float:
    return float(np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max())


@given(data=st.data())
@settings(max_examples=20, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_plant_state_stays_finite_and_orthonormal_under_hostile_commands(data: st.DataObject) -> None:
    d = plant(duration=0.1)
    core = d.core
    src = HypothesisSource(data)
    burst = data.draw(st.integers(0, 6))

    def respond(msg: Any) -> list[tuple[str, bytes]]:
        i = msg.index
        genuine = valid("cmd", tick=msg.tick, stage=msg.stage, index=i)
        out = [(K.cmd(i), hostile(src, "cmd", genuine, tick=msg.tick)) for _ in range(burst)]  # hostile ones first
        if data.draw(st.integers(0, 9)) == 0:
            out.append((K.control(), hostile(src, "control", valid("control"), tick=msg.tick)))
        return [*out, (K.cmd(i), genuine)]

    run_lockstep(d, respond)
    assert core.status in ("ok", "stopped")  # a hostile "stop" may end it early, nothing else
    assert len(core.tips) == core.ticks + 1 or core.status == "stopped"
    p, R = np.asarray(core.p), np.asarray(core.R)
    assert np.isfinite(p).all() and np.isfinite(R).all()
    # Each Euler step multiplies R by a Rodrigues rotation E = I + aK + bK^2 (each entry a few roundings) and each
    # entry of R E is a 3-term dot product (gamma_3 = 3 eps): the Gram error grows by at most 2(4 + 3) + 2 = 16 eps
    # a step, from the initial frames' own (a step more).  Measured: about 0.5 eps a step.
    assert orthonormality_error(R) <= (len(core.tips) + 1) * 16 * EPS
    d.decoded(max_index=N)


def to_every_segment(v: list[float]) -> Any:
    """A responder that sends every segment's command for the very round, the dead segment 2's included."""
    def respond(msg: Any) -> list[tuple[str, bytes]]:
        return [(K.cmd(i), valid("cmd", tick=msg.tick, stage=msg.stage, index=i, v=v)) for i in (1, 2, 3)]
    return respond


def assert_held_still(core: PlantCore, p2: np.ndarray, r2: np.ndarray) -> None:
    assert core.status == "ok" and len(core.tips) == core.ticks + 1
    assert np.array_equal(core.p[1], p2) and np.array_equal(core.R[1], r2), (core.p[1], p2)
    assert not np.array_equal(core.p[0], initial_state(N, D.SEGMENT_LENGTH, D.INIT_BEND)[0][0])


def test_plant_lockstep_holds_a_segment_dead_at_the_start_still_whatever_it_is_sent() -> None:
    s = PlantSettings(segments=N, duration=0.05, cmd_timeout=0.05, start_timeout=1.0)
    d = Driver(PlantCore(s, log=LOG))
    core = d.core
    for i in (1, 3):
        d.liveliness(K.alive(i), True)
    d.liveliness(K.leader_alive(), True)
    d.timer()  # the start timeout: the run starts without segment 2
    assert core.start_missing == [2] and core.phase == "running"
    p2, r2 = np.array(core.p[1]), np.array(core.R[1])
    run_lockstep(d, to_every_segment([5.0, 5.0, 0.0]))
    assert_held_still(core, p2, r2)


def test_plant_lockstep_holds_a_segment_that_dies_in_a_round_still() -> None:
    """A segment whose token vanished is held still from then on: its command for the round it died in,
    arriving after the death, is not applied (the death drops one that came before it, too)."""
    d = plant(duration=0.05)  # the run has started: round 0 expects segments 1, 2 and 3
    core = d.core
    d.liveliness(K.alive(2), False)
    p2, r2 = np.array(core.p[1]), np.array(core.R[1])
    run_lockstep(d, to_every_segment([5.0, 5.0, 0.0]))
    assert_held_still(core, p2, r2)


def test_plant_lockstep_refuses_commands_of_other_rounds_repeats_and_absurd_rates() -> None:
    d = plant()
    core = d.core
    assert (core.tick, core.stage) == (0, 0) and core.round_open
    refused = ((1, valid("cmd", tick=1, index=1)), (1, valid("cmd", tick=0, stage=1, index=1)),
               (1, valid("cmd", tick=0, index=1, v=[D.MAX_CMD_RATE * 2, 0, 0])), (4, valid("cmd", tick=0, index=4)))
    for i, raw in refused:
        d.message(K.cmd(i), raw)
    d.message(K.cmd(1), valid("cmd", tick=0, index=1))
    d.message(K.cmd(1), valid("cmd", tick=0, index=1))
    assert core.rejects.by_reason == {"future": 2, "range": 1, "index": 1, "duplicate": 1}
    assert set(core.round_cmds) == {1} and core.tick == 0


@given(data=st.data())
@FUZZ
def test_plant_realtime_keeps_only_sane_commands(data: st.DataObject) -> None:
    d = plant("realtime", duration=10.0)
    core = d.core
    core.tick = 50
    src = HypothesisSource(data)
    for _ in range(data.draw(st.integers(1, 20))):
        i = data.draw(st.integers(1, N))
        kind = data.draw(st.sampled_from(["cmd", "cmd", "control"]))
        key = K.cmd(i) if kind == "cmd" else K.control()
        base = valid(kind, tick=data.draw(st.sampled_from([48, 49, 50, 51])), index=i)
        d.message(key, hostile(src, kind, base, tick=50))
    for i, (v, w, _t) in core.latest_cmds.items():
        assert 1 <= i <= N and len(v) == len(w) == 3
        assert all(math.isfinite(x) and abs(x) <= D.MAX_CMD_RATE for x in (*v, *w))
        assert core.cmd_ticks[i] <= 50  # never a command for a tick the plant has not sensed


def test_plant_realtime_rejects_future_and_reordered_commands() -> None:
    d = plant("realtime", duration=10.0)
    core = d.core
    core.tick = 50
    d.message(K.cmd(1), valid("cmd", tick=51, index=1))
    assert 1 not in core.latest_cmds and core.rejects.by_reason == {"future": 1}
    d.message(K.cmd(1), valid("cmd", tick=50, index=1))
    d.message(K.cmd(1), valid("cmd", tick=48, index=1, v=[9.0, 9.0, 9.0]))
    d.message(K.cmd(1), valid("cmd", tick=50, index=1, v=[9.0, 9.0, 9.0]))
    assert list(core.latest_cmds[1][0]) == [0.1, -0.2, 0.0]
    assert core.rejects.by_reason == {"future": 1, "stale": 2}
    d.message(K.cmd(2), valid("cmd", tick=50 - core.max_cmd_lag - 1, index=2))  # answers a sense long gone
    assert 2 not in core.latest_cmds and core.rejects.by_reason["stale"] == 3


# ======================================================================= recorder


def all_doubles_finite(msg: Any) -> bool:
    return all(math.isfinite(float(x)) for f in msg.DESCRIPTOR.fields if f.type == f.TYPE_DOUBLE
               for x in (getattr(msg, f.name) if f.is_repeated else [getattr(msg, f.name)]))


@given(data=st.data())
@settings(max_examples=20, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_recorder_files_anything_verbatim_and_draws_only_what_is_a_robot(
        data: st.DataObject, tmp_path_factory: pytest.TempPathFactory) -> None:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from recorder.recording import Recording

    out = tmp_path_factory.mktemp("rec") / "r.mcap"
    core = RecorderCore(log=LOG)
    rec = Recording(out, scene_every=1, log=LOG, malformed=core.malformed)
    src = HypothesisSource(data)
    keyed = {"sense": K.sense(2), "state": K.state(2), "cmd": K.cmd(2), "term": K.term(), "tip": K.tip(),
             "target": K.target(), "event": K.event(), "control": K.control()}
    fed: list[tuple[str, bytes]] = []

    def feed(key: str, payload: bytes, log_time: int) -> None:
        fed.append((key, payload))
        filed = core.file(key, payload, log_time, 0.0)
        assert 0 <= filed.publish_time <= 2**63 - 1
        rec.write(filed, 0.0)

    big = 2**32 - 1  # the largest index a Sense can carry, and a tip claiming that many segments
    with np.errstate(over="raise", invalid="raise"):  # an overflow or a NaN while drawing raises ("view")
        for tick in range(3):
            for kind, key in keyed.items():
                good = valid(kind, tick=tick, index=2)
                feed(key, good, 1_000_000 + tick)
                feed(key, hostile(src, kind, good, tick=tick), 1_000_000 + tick)
        feed(K.sense(big), valid("sense", tick=5, index=big, n=big), 1)
        feed(K.tip(), codec.encode_tip(5, 0, 0.05, [0, 1, 0], np.eye(3), big, big), 1)
        feed(K.sense(2), valid("sense", tick=6, index=2), 1)
        feed("concord/arm/not/a/key", b"\xff", 1)
        rec.finish(2_000_000)
    assert core.malformed.by_reason.get("view", 0) == 0  # the scene copes by itself; the catch-all stays idle
    assert core.dropped.total == 2  # the key of no message, and the index past D.MAX_SEGMENTS: dropped
    fed = [(key, payload) for key, payload in fed if key not in (K.sense(big), "concord/arm/not/a/key")]
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        recorded = [(ch.topic, bytes(m.data)) for _s, ch, m in reader.iter_messages(log_time_order=False)
                    if ch.topic != "/scene"]
        f.seek(0)
        scenes = [m for _s, _c, _m, m in make_reader(f, decoder_factories=[DecoderFactory()])
                  .iter_decoded_messages(topics=["/scene"])]
    assert recorded == fed  # every payload, valid or not, verbatim and in order
    assert scenes  # the genuine ticks were drawn
    for scene in scenes:
        for entity in scene.entities:
            xyz = [(q.x, q.y, q.z) for line in entity.lines for q in line.points]
            xyz += [(s.pose.position.x, s.pose.position.y, s.pose.position.z) for s in entity.spheres]
            assert np.isfinite(xyz).all()


def test_scenes_draw_only_chords_that_are_a_robot() -> None:
    from recorder.scene import MAX_COORDINATE, drawable_chord, drawable_point

    eye = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
    turn = [math.cos(0.3), -math.sin(0.3), 0, math.sin(0.3), math.cos(0.3), 0, 0, 0, 1.0]
    assert drawable_chord([1.0, 2.0, 0.0], eye) and drawable_chord([-MAX_COORDINATE, 0.0, 0.0], turn)
    assert not drawable_chord([2 * MAX_COORDINATE, 0.0, 0.0], eye)
    assert not drawable_chord([1.0, math.nan, 0.0], eye)
    assert not drawable_chord([1.0, 2.0, 0.0], [math.nan] * 9)  # NaN passes every comparison: checked first
    assert not drawable_chord([1.0, 2.0, 0.0], [2.0, 0, 0, 0, 2.0, 0, 0, 0, 2.0])
    assert not drawable_chord([1.0, 2.0, 0.0], [1.0, 0, 0, 0, 1.0, 0, 0, 0, -1.0])  # a reflection
    assert drawable_point([0.0, 1e9, -1e9]) and not drawable_point([0.0, math.inf, 0.0])
    assert drawable_point([MAX_COORDINATE] * 3) and not drawable_point([0.0, 0.0, MAX_COORDINATE * (1 + 1e-15)])


# ======================================================================= the live Rerun view


def rrd_numbers(path: str) -> dict[str, list[float]]:
    """Every float an .rrd holds, by entity path (``/robot/tip``; the static set-up included)."""
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    out: dict[str, list[float]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        for column in batch.columns:
            values = column
            while pa.types.is_list(values.type) or pa.types.is_large_list(values.type) or \
                    pa.types.is_fixed_size_list(values.type):
                values = pc.list_flatten(values)
            if pa.types.is_floating(values.type):
                out.setdefault(str(chunk.entity_path), []).extend(v for v in values.to_pylist() if v is not None)
    return out


def test_rerun_view_keeps_an_extrapolated_time_on_its_timeline(tmp_path: Any) -> None:
    """A sense at tick 1 and 1e9 s makes dt 1e9; a term at tick 2**61 would sit at 2.3e27 s, beyond the
    int64-nanosecond timeline: it is drawn at 0 s instead of making Rerun drop the whole batch."""
    import warnings

    from recorder.messages import parse
    from recorder.rerun_view import RerunView, close_stream, open_stream

    rec = open_stream("save:" + str(tmp_path / "v.rrd"))
    view = RerunView(rec, every=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        view.add("sense", parse("sense", codec.encode_sense(1, 0, 2, 1.0e9, [1.0, 0.0, 0.0], np.eye(3),
                                                            True, False, True), 2))
        view.add("term", parse("term", codec.encode_term(2**61, 0, 2, [0.1, 0.0, 0.0]), None))
        view.flush(final=True)
    close_stream(rec)
    assert view._time(2**61) == 0.0 and view._time(3) == 3.0e9


@pytest.mark.filterwarnings("error::RuntimeWarning", "error:send_columns")
def test_rerun_view_draws_no_term_whose_error_its_receiver_refuses(tmp_path: Any) -> None:
    """A term with a NaN or negative |E| (the fuzz above once fed one) is not drawn; the genuine ones are."""
    from recorder.messages import parse
    from recorder.rerun_view import ERROR, RerunView, close_stream, open_stream

    path = str(tmp_path / "v.rrd")
    rec = open_stream("save:" + path)
    view = RerunView(rec, every=1)
    for tick, error in enumerate([1.5, math.nan, -1.0, math.inf, 0.5]):
        view.add("tip", parse("tip", valid("tip", tick=tick)))
        view.add("term", parse("term", codec.encode_term(tick, 0, 2, [0.1, 0.0, 0.0], 0, error)))
    view.flush(final=True)
    close_stream(rec)
    assert rrd_numbers(path)[f"/{ERROR}"] == [1.5, 0.5]


@pytest.mark.filterwarnings("error::RuntimeWarning", "error:send_columns")
@given(data=st.data())
@settings(max_examples=10, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
def test_rerun_view_draws_anything_it_is_fed_and_only_finite_numbers(
        data: st.DataObject, tmp_path_factory: pytest.TempPathFactory) -> None:
    """The live Rerun view (also ``concord replay`` of a hostile MCAP) copes with every message that parses,
    draws the genuine ticks, and nothing it writes is NaN or infinite."""
    from recorder.messages import parse
    from recorder.rerun_view import ARCS, TIP, RerunView, close_stream, open_stream

    path = str(tmp_path_factory.mktemp("rrd") / "v.rrd")
    rec = open_stream("save:" + path)
    view = RerunView(rec, every=1)
    src = HypothesisSource(data)
    added = 0
    for tick in range(4):
        for kind in ("sense", "tip", "term", "event"):
            good = valid(kind, tick=tick, index=2)
            for raw in (good, hostile(src, kind, good, tick=tick)):
                try:
                    msg = parse(kind, raw, 2 if kind == "sense" else None)
                except codec.BadMessage:
                    continue
                view.add(kind, msg)
                added += 1
        view.flush()
    view.flush(final=True)
    close_stream(rec)
    assert view.messages == added and view.logged_ticks >= 1
    numbers = rrd_numbers(path)
    assert f"/{TIP}" in numbers and f"/{ARCS}" in numbers  # the genuine tips and arcs were drawn
    for entity, values in numbers.items():
        assert all(map(math.isfinite, values)), entity
