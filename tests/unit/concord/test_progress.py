"""The progress line of ``concord up`` (concord/launch/launcher.py ``ProgressView``): what it says from what the
monitor hears, with the time passed in."""

from __future__ import annotations

from bus_config.defaults import HELD_WINDOW
from concord.launch.launcher import ProgressView


def view() -> ProgressView:
    return ProgressView(dt=0.01, duration=40.0, waypoints=1, plant_log="/run/logs/plant.log")


def test_before_any_tick_it_waits_for_the_plant() -> None:
    assert "waiting for the plant's first tick" in view().line(0.0)


def test_the_plants_tip_moves_the_tick_without_a_term() -> None:
    """The tip comes over the monitor's own link to the plant: a leader unheard does not hide the run's progress."""
    v = view()
    v.on_tip(593)
    line = v.line(0.0)
    assert line.startswith("tick 593  t 5.93/40 s")
    assert "no term heard from the leader yet" in line
    assert "first tick" not in line
    assert v.fraction() == 593 * 0.01 / 40.0


def test_the_term_gives_the_error_and_a_late_term_moves_no_tick_back() -> None:
    v = view()
    v.on_tip(10)
    v.on_term(9, 0.25, 0)
    line = v.line(0.0)
    assert line.startswith("tick 10 ")
    assert "|E| 2.500e-01 cm" in line


def test_waypoints_are_named_once_a_term_says_which() -> None:
    v = ProgressView(0.01, 40.0, waypoints=50)
    v.on_tip(3)
    assert "waypoint" not in v.line(0.0)
    v.on_term(3, 1.0, 2)
    assert "waypoint 3/50" in v.line(0.0)


def test_a_segment_is_held_from_its_stale_event_until_it_is_back() -> None:
    v = view()
    v.on_tip(5)
    v.on_event("stale", 15, now=2.0)
    v.on_event("stale", 14, now=1.0)
    v.on_event("rejoin", 3, now=1.0)  # not a hold
    v.on_event("stale", 0, now=1.0)  # no segment
    line = v.line(100.0)  # silent still, however long ago it went
    assert line.startswith("tick 5  t 0.05/40 s  held still: segments 14, 15  ")  # first: a bar is cut
    v.on_event("rejoin", 14, now=101.0)
    v.on_event("death", 15, now=101.0)
    line = v.line(101.0)
    assert "held" not in line  # back, and their holds began long before the window
    assert "  dead: segment 15  " in line  # dead, and held still for it by the plant, until it joins again
    v.on_event("join", 15, now=120.0)
    assert "dead" not in v.line(120.0)


def test_a_segment_held_at_every_round_and_back_at_the_next_shows_for_the_window() -> None:
    """A pair whose link never came up: the plant holds it at each round's timeout and it is back at the next."""
    v = view()
    v.on_tip(5)
    v.on_event("stale", 15, now=2.0)
    v.on_event("rejoin", 15, now=2.1)
    v.on_event("stale", 14, now=1.0)
    v.on_event("join", 14, now=1.1)
    line = v.line(1.0 + HELD_WINDOW)
    assert "held lately: segments 14, 15  " in line and "held still" not in line  # both are back
    assert "held lately: segment 15  " in v.line(1.5 + HELD_WINDOW)
    assert "held" not in v.line(2.5 + HELD_WINDOW)
    v.on_event("stale", 14, now=3.0)  # held again, 15 back since a hold within the window
    assert "held still: segment 14  held lately: segment 15  " in v.line(3.0)


def test_each_segments_first_hold_is_one_note_naming_the_plants_log() -> None:
    v = view()
    assert v.notes() == []
    v.on_event("stale", 3, now=1.0)
    assert v.notes() == ["segment 3 held still: no command within the timeout (see /run/logs/plant.log)"]
    v.on_event("rejoin", 3, now=2.0)
    v.on_event("stale", 3, now=3.0)  # held again: no second note
    v.on_event("stale", 4, now=3.0)
    assert [note.split(":")[0] for note in v.notes()] == ["segment 4 held still"]
    assert v.notes() == []


def test_a_zero_duration_is_all_done() -> None:
    assert ProgressView(0.01, 0.0).fraction() == 1.0


def test_a_hold_of_the_segment_a_fault_acts_on_names_the_fault_not_its_neighbours() -> None:
    """A segment the launcher stopped is held with its neighbours silent too (they wait for its state): its note
    names its own fault, theirs the stopped neighbour; after the fault's end a new hold is told as before."""
    v = view()
    v.on_event("fault", 3, now=0.5, detail={"spec": "stop:seg3@3s+2sw", "phase": "start"})
    v.on_event("stale", 3, now=1.0, detail={"neighbours_silent": [2, 4]})
    v.on_event("stale", 2, now=1.0, detail={"neighbours_silent": [3]})
    assert v.notes() == [
        "segment 2 held still: no command within the timeout (its neighbour 3 is silent too: it may be waiting "
        "for its state; see /run/logs/plant.log)",
        "segment 3 held still: no command within the timeout (the fault stop:seg3@3s+2sw acts on it; see "
        "/run/logs/plant.log)",
    ]
    v.on_event("fault", 5, now=2.0, detail={"spec": "kill:seg5@1s"})  # a kill has no end: its death ends it here
    v.on_event("death", 5, now=2.1)
    v.on_event("join", 5, now=2.5)
    v.on_event("stale", 5, now=3.0, detail={"neighbours_silent": [4]})
    v.on_event("fault", 4, now=2.0, detail={"spec": "stop:seg4@5s+1s"})
    v.on_event("fault_end", 4, now=3.0, detail={"spec": "stop:seg4@5s+1s"})
    v.on_event("stale", 4, now=4.0, detail={"neighbours_silent": [3]})
    assert v.notes() == ["segment 4 held still: no command within the timeout (its neighbour 3 is silent too: it "
                         "may be waiting for its state; see /run/logs/plant.log)",
                         "segment 5 held still: no command within the timeout (its neighbour 4 is silent too: it "
                         "may be waiting for its state; see /run/logs/plant.log)"]


def test_a_hold_that_may_be_a_silent_neighbours_or_the_leaders_says_so() -> None:
    """The plant's stale event says when the held segment's neighbour was silent too (it may only be waiting for
    its state) or when it is the live end (waiting for the leader's term): the note passes that on."""
    v = view()
    v.on_event("stale", 1, now=1.0, detail={"detected_by": "cmd timeout", "neighbours_silent": [2]})
    v.on_event("stale", 3, now=1.0, detail={"neighbours_silent": [2, 4]})
    v.on_event("stale", 5, now=1.0, detail={"waits_for_term": True})
    v.on_event("stale", 6, now=1.0, detail={"neighbours_silent": "2", "waits_for_term": "yes"})  # not the plant's
    assert v.notes() == [
        "segment 1 held still: no command within the timeout (its neighbour 2 is silent too: it may be waiting "
        "for its state; see /run/logs/plant.log)",
        "segment 3 held still: no command within the timeout (its neighbours 2 and 4 are silent too: it may be "
        "waiting for their state; see /run/logs/plant.log)",
        "segment 5 held still: no command within the timeout (the live end: it may be waiting for the leader's "
        "term; see /run/logs/plant.log)",
        "segment 6 held still: no command within the timeout (see /run/logs/plant.log)",
    ]


def test_with_every_agent_dead_it_says_how_long_the_plant_waits_for_one() -> None:
    """The plant ends a run with no agent live once ``start_timeout`` has passed since the last died
    (plant/core.py ``_time_out``); meanwhile its tick stands still, and the line says why and for how long."""
    v = ProgressView(0.01, 40.0, segments=2, start_timeout=60.0)
    v.on_tip(25)
    v.on_event("death", 1, 10.0)
    assert "no segment agent live" not in v.line(10.0)  # one of two gone: the run goes on
    v.on_event("death", 2, 12.0)
    line = v.line(42.0)
    assert "tick 25  t 0.25/40 s  no segment agent live: the run ends if none is back within 30 s " \
           "(--start-timeout 60)" in line, line
    assert "within 0 s" in v.line(80.0)
    v.on_event("join", 2, 50.0)  # a restarted agent: live again
    assert "no segment agent live" not in v.line(50.0)


def test_with_every_agent_dead_a_realtime_run_holds_the_robot_and_counts_nothing_down() -> None:
    """Only a lockstep plant ends a run with no agent live (plant/core.py ``_time_out``); a realtime one ticks on to
    the end of its duration, holding every segment still."""
    v = ProgressView(0.01, 40.0, segments=1, start_timeout=60.0, mode="realtime")
    v.on_tip(25)
    v.on_event("death", 1, 10.0)
    line = v.line(100.0)
    assert "no segment agent live: the robot is held still until one joins" in line, line
    assert "start-timeout" not in line and "run ends" not in line, line


# ---------------------------------------------------------------- found by a mutation campaign


def test_a_segments_note_gives_why_its_first_hold_came_not_a_later_ones() -> None:
    """The note is of the first hold: a second stale event before the note, with another detail, changes not why
    the first came."""
    v = view()
    v.on_event("stale", 2, now=1.0, detail={"neighbours_silent": [3]})
    v.on_event("stale", 2, now=1.5, detail={"waits_for_term": True})
    assert v.notes() == ["segment 2 held still: no command within the timeout (its neighbour 3 is silent too: it "
                         "may be waiting for its state; see /run/logs/plant.log)"]


def test_the_fraction_done_stops_at_one_past_the_runs_duration() -> None:
    """A tick beyond duration / dt (the last tick, a late tip) is the whole run, never more."""
    v = ProgressView(0.01, 1.0)
    v.on_tip(50)
    assert v.fraction() == 0.5
    v.on_tip(150)
    assert v.fraction() == 1.0


def test_an_event_of_no_segment_holds_nothing() -> None:
    """Events of segment 0 (the plant's, the leader's) name no segment: none is held or dead from them."""
    v = ProgressView(0.01, 40.0, segments=1)
    v.on_tip(1)
    v.on_event("stale", 0, now=1.0)
    v.on_event("death", 0, now=1.0)
    assert v.held_now(1.0) == ([], []) and v.notes() == [] and "no segment agent live" not in v.line(1.0)


def test_a_late_tip_moves_no_tick_back() -> None:
    """Tips may come out of order (a re-sent or delayed one): the line shows the newest tick heard."""
    v = view()
    v.on_tip(120)
    v.on_tip(80)
    assert v.line(0.0).startswith("tick 120  t 1.20/40 s")


def test_a_neighbour_named_by_true_is_no_segment() -> None:
    """A JSON ``true`` among the silent neighbours is no segment number (Python's bool is an int): not named."""
    from concord.launch.launcher import hold_reason

    assert hold_reason({"neighbours_silent": [True, 4]}) == ("its neighbour 4 is silent too: it may be waiting for "
                                                             "its state")
    assert hold_reason({"neighbours_silent": [True]}) == ""


def test_where_a_run_had_got_is_its_last_tick_and_once_a_term_came_its_error_and_waypoint() -> None:
    """What ``concord up`` says of a run that ended early (``reached_text``, and the ``--json`` line's
    ``reached``)."""
    from concord.cli.main import reached_text

    v = ProgressView(0.01, 30.0, waypoints=3)
    assert v.reached() is None and reached_text(v.reached(), 30.0) == ""
    v.on_tip(975)
    assert v.reached() == {"tick": 975, "sim_time": 9.75}
    assert reached_text(v.reached(), 30.0) == ", at tick 975 (9.75 of 30 s)"
    v.on_tip(30)
    assert v.reached() == {"tick": 975, "sim_time": 9.75}  # a late tip moves no tick back
    v.on_term(980, 2.729e-3, 1)
    assert v.reached() == {"tick": 980, "sim_time": 9.8, "error": 2.729e-3, "waypoint": 2}
    short = ProgressView(0.1, 1.0)
    short.on_tip(3)
    assert short.reached() == {"tick": 3, "sim_time": 0.3}  # rounded: 3 * 0.1 is 0.30000000000000004
    assert reached_text(v.reached(), 30.0) == ", at tick 980 (9.80 of 30 s), |E| 2.729e-03 cm"


def test_the_last_json_line_of_a_run_that_ended_early_says_where_it_had_got(capsys) -> None:
    import json

    from concord.cli.entry import print_run_end

    print_run_end("ended_early", 130, "runs/x", {"tick": 5, "sim_time": 0.05})
    print_run_end("ended_early", 130, None)
    first, second = (json.loads(line) for line in capsys.readouterr().out.splitlines())
    assert first == {"status": "ended_early", "exit": 130, "run_dir": "runs/x", "reached": {"tick": 5,
                                                                                             "sim_time": 0.05}}
    assert second == {"status": "ended_early", "exit": 130, "run_dir": None}


def test_a_sim_stopped_while_it_records_says_its_recording_is_kept(tmp_path, capsys, monkeypatch) -> None:
    """Ctrl-C of ``sim --record`` leaves the MCAP written so far (its chunks closed as they go): once the writer
    has it open, the line says so; before that (an earlier run's file still in its place), or for a file that
    holds nothing, it says nothing of it."""
    import signal

    import concord.cli.entry as entry
    from concord.cli.entry import stopped_early

    stop = KeyboardInterrupt()
    record = tmp_path / "run.mcap"
    record.write_bytes(b"an earlier run's recording")
    monkeypatch.setattr(entry, "recording_underway", None)
    assert stopped_early(stop, ["sim", "--record", str(record)]) == 128 + signal.SIGINT
    assert capsys.readouterr().err == "concord: interrupted\n"
    monkeypatch.setattr(entry, "recording_underway", str(record))
    assert stopped_early(stop, ["sim", "--rec", str(record)]) == 130
    assert capsys.readouterr().err == (f"concord: interrupted; {record} keeps what was recorded (concord report, "
                                       "replay and resim read it)\n")
    record.write_bytes(b"")
    assert stopped_early(stop, ["sim", "--record", str(record)]) == 130
    assert capsys.readouterr().err == "concord: interrupted\n"
