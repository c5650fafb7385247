"""Waypoint files (tip_leader/trajectory_file.py): what a walk found read wrong or said unclearly.

* a JSON point object takes x, y and z only (an unknown key was dropped: ``"Z"`` ran at z = 0);
* a CSV header is ``x,y`` or ``x,y,z`` (the columns are read in that order: ``y,x`` swapped the axes);
* a JSON file's errors count its points from 1, as a CSV's count its lines.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tip_leader.trajectories import WaypointError
from tip_leader.trajectory_file import load_waypoints


def _load(tmp_path: Path, name: str, text: str) -> list[list[float]]:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return load_waypoints(path).tolist()


def _refused(tmp_path: Path, name: str, text: str) -> str:
    with pytest.raises(WaypointError) as info:
        _load(tmp_path, name, text)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{tmp_path / name}: "), message
    return message[len(f"{tmp_path / name}: "):]  # what follows the file's name


@pytest.mark.parametrize("point", ['{"x": -1, "y": 3, "Z": 1.5}', '{"x": -1, "y": 3, "w": 0}'])
def test_a_json_point_with_an_unknown_key_is_refused(tmp_path: Path, point: str) -> None:
    message = _refused(tmp_path, "w.json", f'{{"waypoints": [[0, 3], {point}]}}')
    key = "Z" if "Z" in point else "w"
    assert f"waypoint 2: unknown key '{key}' (allowed: x, y, z)" in message, message
    assert _load(tmp_path, "ok.json", '[{"x": -1, "y": 3, "z": 1.5}, {"z": 0.5, "y": 2, "x": 1}]') == [
        [-1.0, 3.0, 1.5], [1.0, 2.0, 0.5]]  # x, y and z, in any order, still read


@pytest.mark.parametrize(("text", "words"), [
    ('[{"y": 3}]', "waypoint 1: missing 'x'"),
    ('[[0, 3], {"x": -1}]', "waypoint 2: missing 'y'"),
    ('[[0, 3], [1, 2, 3]]', "waypoint 2: 3 coordinates where waypoint 1 has 2"),
    ('[[0, 3], [1, "2"]]', "waypoint 2: coordinates must be numbers"),
    ('[[0, 3], [1]]', "waypoint 2: expected 2 or 3 numbers"),
    ('[[0, 3], [1, 2], [900000, 900000]]', "waypoint 3 lies farther than"),
    ('[[0, 3], [1, 2], [1e400, 2]]', "waypoint 3: coordinates must be finite numbers"),  # JSON's inf
])
def test_json_errors_count_points_from_1(tmp_path: Path, text: str, words: str) -> None:
    message = _refused(tmp_path, "w.json", text)
    assert words in message, message


@pytest.mark.parametrize(("header", "words"), [
    ("y,x", "line 1: the header must be x,y or x,y,z (the columns are read in that order), got 'y,x'"),
    ("x,z", "got 'x,z'"),
    ("x_cm,y_cm", "got 'x_cm,y_cm'"),
    ("x,y,z,w", "got 'x,y,z,w'"),
    ("x,y,", "line 1: the header 'x,y,' ends in a comma (an empty column): give x,y or x,y,z"),
])
def test_a_csv_header_other_than_x_y_is_refused(tmp_path: Path, header: str, words: str) -> None:
    """Columns are read by position: a header ``y,x`` read as x,y would swap the axes without a word."""
    message = _refused(tmp_path, "w.csv", f"{header}\n3,-1\n")
    assert words in message and "not a number" not in message, message


def test_a_csv_header_of_x_y_or_x_y_z_reads_and_names_the_width_of_its_rows(tmp_path: Path) -> None:
    for header in ("x,y", "X,Y", " x , y ", "x, y"):  # any case, spaces allowed
        assert _load(tmp_path, "w.csv", f"# comment\n{header}\n-1,3\n2,4\n") == [[-1.0, 3.0, 0.0], [2.0, 4.0, 0.0]]
        assert _load(tmp_path, "z.csv", f"{header},Z\n-1,3,1\n") == [[-1.0, 3.0, 1.0]]
    message = _refused(tmp_path, "w.csv", "x,y,z\n-1,3\n")
    assert "line 2: 2 values where the header names 3" in message, message
    assert _refused(tmp_path, "v.csv", "-1,3\n1,2,3\n") == "line 2: 3 values where the first row has 2"
    for text, words in (("l.5,3\n-1,3\n", "line 1: not a number"),  # a typo in a number, not a header
                        ("2;2;2\n", "line 1: not a number"),
                        ("x,y\nfoo,bar\n1,2\n", "line 2: not a number")):  # one header only, first
        message = _refused(tmp_path, "d.csv", text)
        assert words in message and "header" not in message, message


@pytest.mark.parametrize(("text", "words"), [
    ("x,y\n1,2\n# a comment\n\nnan,1\n", "line 5: coordinates must be finite numbers"),
    ("# corners\nx,y\n1,2\n3,4\n2e6,1\n", "line 5: the point lies farther than 1e+06 cm from the base"),
    ("1,2\n-inf,4\n", "line 2: coordinates must be finite numbers"),
])
def test_csv_errors_name_the_line_of_a_bad_point(tmp_path: Path, text: str, words: str) -> None:
    """A point that is not finite, or too far, by its line (comments, blank lines and the header counted), as the
    file's other errors are."""
    message = _refused(tmp_path, "w.csv", text)
    assert message == words, message


# ----------------------------------------------------------------------------- found by a mutation campaign


def test_a_header_cell_may_begin_with_an_underscore(tmp_path: Path) -> None:
    """``_x,_y`` is a header (a column name may begin with ``_``), refused as one, not as numbers."""
    message = _refused(tmp_path, "w.csv", "_x,_y\n1,2\n")
    assert "line 1: the header must be x,y or x,y,z" in message and "not a number" not in message, message


def test_a_json_object_takes_only_its_waypoints_key(tmp_path: Path) -> None:
    message = _refused(tmp_path, "w.json", '{"waypoints": [[0, 3]], "gamma": 0.1}')
    assert message == "expected a list or an object with only a 'waypoints' key", message


def test_a_json_boolean_is_no_coordinate(tmp_path: Path) -> None:
    """JSON true is no number, though Python's bool is an int."""
    assert "waypoint 2: coordinates must be numbers" in _refused(tmp_path, "w.json", "[[0, 3], [true, 2]]")


def test_a_json_file_is_read_as_json_whatever_the_case_of_its_suffix(tmp_path: Path) -> None:
    assert _load(tmp_path, "W.JSON", '{"waypoints": [[-1, 3, 0.5]]}') == [[-1.0, 3.0, 0.5]]


def test_a_csv_of_max_waypoints_reads_and_one_more_is_refused(tmp_path: Path) -> None:
    from bus_config.defaults import MAX_WAYPOINTS

    rows = "".join(f"{k % 7 - 3},{k % 5 + 1}\n" for k in range(MAX_WAYPOINTS))
    assert len(_load(tmp_path, "max.csv", rows)) == MAX_WAYPOINTS
    message = _refused(tmp_path, "over.csv", rows + "1,2\n")
    assert message == f"more than {MAX_WAYPOINTS} waypoints", message
