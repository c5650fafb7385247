"""The Rerun view's bookkeeping (recorder/rerun_view.py) fed decoded messages directly, without a viewer: which
samples it draws, when a tick's frame is complete, which target it logs, and the robot's limits it colours by.

The stream is a stand-in that takes whatever is logged; the frames the view would draw are caught where they
are handed to the arcs and links (``_log_frames``).  What the .rrd holds is tests/unit/recorder/test_rerun_replay.py's.
"""

from __future__ import annotations

import json
from typing import Any

import chain_messages as chain
import numpy as np
import pytest
from chain_messages import term, tip

from bus_config.wire import codec
from recorder.messages import parse
from recorder.rerun_view import RerunView, RobotLimits, _event_text, served_ports


class NullStream:
    """Takes every log and column batch, keeps nothing."""

    def log(self, *_args: Any, **_kw: Any) -> None:
        pass

    def send_columns(self, *_args: Any, **_kw: Any) -> None:
        pass


class Frames:
    """The configurations a view hands to its arc drawing: tick -> (P, REL)."""

    def __init__(self, view: RerunView) -> None:
        self.got: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        view._log_frames = self.log  # type: ignore[method-assign]

    def log(self, ticks: list[int], P: np.ndarray, REL: np.ndarray) -> None:
        for k, t in enumerate(ticks):
            assert t not in self.got, t  # each tick drawn once
            self.got[t] = (P[k].copy(), REL[k].copy())


def view(every: int = 1) -> RerunView:
    return RerunView(NullStream(), every=every)  # type: ignore[arg-type]


def sense(tick: int, index: int, n: int, p: list[float] | None = None, stage: int = 0,
          sim_time: float | None = None) -> Any:
    """A chain's sense (tests/support/chain_messages.py), its chord along x as long as its index unless given."""
    return chain.sense(tick, index, n, p or [float(index), 0.0, 0.0], stage, sim_time)


def event(kind: str, detail: Any = "", **kw: Any) -> Any:
    return parse("event", codec.encode_event(kind, "plant", detail=detail, **kw))


# ---------------------------------------------------------------- which samples are drawn


def test_a_resent_sample_of_a_tick_is_drawn_once_and_counted() -> None:
    """Each (kind, index) is drawn with rising ticks: a copy of a tick already drawn (a re-send) is dropped and
    counted with the duplicates, while another segment's sample of that tick is drawn."""
    v = view()
    for msg in (tip(0), tip(1), tip(1), tip(0)):
        v.add("tip", msg)
    for msg in (sense(0, 1, 2), sense(0, 2, 2), sense(0, 1, 2)):
        v.add("sense", msg)
    for msg in (term(0), term(0)):
        v.add("term", msg)
    assert v._tip.ticks == [0, 1] and v._lengths[1].ticks == [0] and v._lengths[2].ticks == [0]
    assert v._error.ticks == [0] and v.duplicates == 4 and v.messages == 9


def test_a_term_with_zero_error_is_drawn_and_a_negative_one_is_not() -> None:
    """|E| = 0 (the tip on its target) is an error its receiver takes; |E| < 0 is none."""
    v = view()
    v.add("term", term(0, error=0.0))
    v.add("term", term(1, error=-1.0))
    assert v._error.ticks == [0] and v._error.values == [0.0]


def test_senses_alone_give_the_robots_segments() -> None:
    """Without a tip message, the segments are the highest index sensed: the frame holds every sensed chord."""
    v = view()
    frames = Frames(v)
    for i in (1, 2, 3):
        v.add("sense", sense(0, i, 3))
    v.flush(final=True)
    assert v.segments == 3
    np.testing.assert_array_equal(frames.got[0][0], [[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])


# ---------------------------------------------------------------- frames


def test_a_flush_draws_the_ticks_before_the_newest_and_final_draws_it_too() -> None:
    """The newest tick may still be filling (its other senses on the way): a flush draws every tick before it;
    ``final`` draws it as well.  A segment without a sense in a tick keeps its last chord."""
    v = view()
    frames = Frames(v)
    v.add("tip", tip(0))
    v.add("sense", sense(0, 1, 2))
    v.add("sense", sense(0, 2, 2))
    v.add("sense", sense(1, 1, 2, p=[5.0, 0.0, 0.0]))  # seg 2's sense of tick 1 lost
    v.flush()
    assert sorted(frames.got) == [0]
    v.flush(final=True)
    assert sorted(frames.got) == [0, 1]
    np.testing.assert_array_equal(frames.got[1][0], [[5.0, 0, 0], [2.0, 0, 0]])  # seg 2 as it last was


def test_only_every_kth_ticks_arcs_are_drawn_from_the_chords_as_they_then_are() -> None:
    """``every = 2``: ticks 0 and 2 are drawn; tick 2's frame holds what ticks 1 and 2 sensed (tick 1's
    chords are kept though tick 1 is not drawn)."""
    v = view(every=2)
    frames = Frames(v)
    v.add("tip", tip(0))
    v.add("sense", sense(0, 1, 2))
    v.add("sense", sense(0, 2, 2))
    v.add("sense", sense(1, 2, 2, p=[7.0, 0.0, 0.0]))
    v.add("sense", sense(2, 1, 2, p=[6.0, 0.0, 0.0]))
    v.flush(final=True)
    assert sorted(frames.got) == [0, 2]
    np.testing.assert_array_equal(frames.got[2][0], [[6.0, 0, 0], [7.0, 0, 0]])


# ---------------------------------------------------------------- the target


def test_the_target_is_logged_when_the_tracked_waypoint_changes_and_again_for_a_new_list() -> None:
    """Terms name the waypoint tracked: the target is logged at the first term and each change, not at every
    term; a new waypoint list logs it again at the next term though the index is the same."""
    wps = [[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]
    v = view()
    v.add("event", event("waypoints", {"waypoints": wps, "gain": 1.0}))
    for k, w in enumerate((0, 0, 1, 1, 1)):
        v.add("term", term(k, waypoint=w))
    assert v._target.ticks == [0, 2] and v._target.values == wps
    v.add("event", event("waypoints", {"waypoints": [[3.0, 0.0, 0.0], [4.0, 0.0, 0.0]], "gain": 1.0}, tick=5))
    v.add("term", term(5, waypoint=1))
    v.add("term", term(6, waypoint=1))
    assert v._target.ticks == [0, 2, 5] and v._target.values[-1] == [4.0, 0.0, 0.0]


def test_an_events_sim_time_times_the_terms_of_its_tick() -> None:
    """A term carries no sim time: it is drawn at its tick's, which an event of that tick may give."""
    v = view()
    v.add("event", event("stale", tick=7, sim_time=0.35, segment=2))
    v.add("term", term(7))
    assert v._error.times == [0.35]


# ---------------------------------------------------------------- the robot's limits


def test_a_chord_at_its_length_limit_breaks_none() -> None:
    """Only a length beyond [L_min, L_max] breaks the limit: at either bound exactly it holds."""
    limits = RobotLimits()
    limits.note(event("config", {"length_limits": [[0.5, 1.5], [0.5, 1.5]]}))
    P = np.array([[[0.5, 0.0, 0.0], [1.5, 0.0, 0.0]], [[0.4, 0.0, 0.0], [1.6, 0.0, 0.0]]])
    assert limits.broken(P).tolist() == [[False, False], [True, True]]


def test_a_segments_own_bend_limit_overrides_the_robots() -> None:
    """The config's bend limit holds for every segment; a limit event's bound for segment 2 is segment 2's (and a
    later event does not move a bound already known)."""
    limits = RobotLimits()
    limits.note(event("config", {"bend_limit": 1.0}))
    limits.note(event("limit", {"limit": "bend", "value": 0.6, "bound": 0.5}, segment=2))
    limits.note(event("limit", {"limit": "bend", "value": 0.6, "bound": 0.1}, segment=2))
    limits.note(event("limit", {"limit": "length_max", "value": 3.0, "bound": 2.0}, segment=1))
    limits.note(event("limit", {"limit": "length_max", "value": 3.0, "bound": 9.0}, segment=1))
    a = 0.8  # both arcs bent by 0.8 rad: above segment 2's 0.5, below the robot's 1.0
    chord = [2.0 * np.sin(a / 2.0) / a * np.cos(a / 2.0), 2.0 * np.sin(a / 2.0) / a * np.sin(a / 2.0), 0.0]
    assert limits.broken(np.array([[chord, chord]])).tolist() == [[False, True]]
    assert limits.hi == {1: 2.0} and limits.bend == {0: 1.0, 2: 0.5}


@pytest.mark.parametrize("detail", [{"bend_limit": "nan"}, {"length_limits": [[0.5, "inf"]]}])
def test_a_limit_that_is_no_finite_number_is_not_taken(detail: dict[str, Any]) -> None:
    """A NaN or infinite bound is no limit (it would colour every arc, or none, for nothing)."""
    limits = RobotLimits()
    limits.note(event("config", detail))
    assert limits.bend == {} and limits.hi == {}


def test_a_limit_event_of_a_segment_no_robot_has_is_ignored() -> None:
    limits = RobotLimits()
    for segment in (0, 10**6):
        limits.note(event("limit", {"limit": "length_max", "value": 3.0, "bound": 2.0}, segment=segment))
    assert not limits.known and limits.hi == {}


def test_a_limit_events_line_says_which_side_and_the_unit() -> None:
    low = event("limit", json.dumps({"limit": "length_min", "value": 0.25, "bound": 0.5}), segment=3)
    bend = event("limit", json.dumps({"limit": "bend", "value": 1.25, "bound": 1.0}), segment=1)
    assert _event_text(low) == "[plant] limit seg3: length_min 0.25 cm, below its limit 0.5 cm"
    assert _event_text(bend) == "[plant] limit seg1: bend 1.25 rad, above its limit 1 rad"


def test_served_ports_take_exactly_a_web_and_a_grpc_port() -> None:
    assert served_ports("serve:9090:9876") == (9090, 9876)
    assert all(served_ports(t) is None for t in ("serve:9090", "serve:1:2:3", "serve:a:2", "spawn:1:2"))


def test_a_ticks_time_without_a_stamp_uses_the_first_stamped_ticks_step() -> None:
    """A term at a tick no sense or tip stamped is drawn at ``tick * dt``, dt from the first stamped tick after 0
    (as the recorder files it); a later stamp implying another step does not change it."""
    v = view()
    for k, t in ((5, 0.05), (10, 0.2)):
        v.add("tip", parse("tip", codec.encode_tip(k, 0, t, [0.1, 0.2, 1.9], np.eye(3), 2, 2)))
    v.add("term", term(40))
    assert v.dt == 0.05 / 5 and v._error.times == [40 * (0.05 / 5)]


def test_only_stage_0_samples_are_drawn() -> None:
    """A sense of a later RK4 stage is a trial point, not the robot: no length, no frame, no segment from it; a
    tip claiming more segments than any robot has does not widen the frame."""
    from bus_config.wire.keys import MAX_SEGMENTS

    v = view()
    v.add("sense", sense(0, 1, 1, stage=1))
    assert v._lengths == {} and v._frames == {} and v.segments == 0
    v.add("tip", tip(0, segments=MAX_SEGMENTS + 1))
    assert v.segments == 0 and v._tip.ticks == [0]
