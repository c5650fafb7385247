"""The names of the files the recorder writes: an MCAP's ends in .mcap, a Rerun file's in .rrd."""

from __future__ import annotations

import pytest

from recorder import MCAP_SUFFIX, RRD_SUFFIX, misnamed


@pytest.mark.parametrize("path", ["run.mcap", "runs/a.b/run.mcap", "RUN.MCAP", "..mcap"])
def test_a_name_ending_in_mcap_names_a_recording(path: str) -> None:
    assert misnamed(path, MCAP_SUFFIX) is None


@pytest.mark.parametrize("path", ["view.rrd", "a/b.c/view.RRD"])
def test_a_name_ending_in_rrd_names_a_rerun_file(path: str) -> None:
    assert misnamed(path, RRD_SUFFIX) is None


@pytest.mark.parametrize(("path", "suffix", "other"), [("run.rrd", MCAP_SUFFIX, RRD_SUFFIX),
                                                       ("view.mcap", RRD_SUFFIX, MCAP_SUFFIX)])
def test_the_other_kinds_name_is_refused_naming_both_kinds(path: str, suffix: str, other: str) -> None:
    problem = misnamed(path, suffix)
    assert problem is not None and path in problem and f"({other})" in problem and problem.endswith(f"*{suffix}")


@pytest.mark.parametrize("path", ["run", "run.txt", "run.mcap.bak", "run.mcap/", "runmcap", "run.rrd.mcap.x", ".mcap",
                                  "runs/.rrd", ".rrd"])
@pytest.mark.parametrize("suffix", [MCAP_SUFFIX, RRD_SUFFIX])
def test_any_other_ending_is_refused(path: str, suffix: str) -> None:
    problem = misnamed(path, suffix)
    assert problem is not None and problem.startswith(path) and problem.endswith(f"*{suffix}")


def test_a_hidden_file_named_as_the_suffix_alone_has_no_suffix() -> None:
    """``.mcap`` is a name with no suffix (as ``os.path.splitext`` has it): an earlier one kept aside would be
    ``.mcap.TIME``, no recording's name."""
    import os

    assert os.path.splitext(".mcap")[1] == ""
    problem = misnamed("runs/.mcap", MCAP_SUFFIX)
    assert problem is not None and problem.endswith("*.mcap")
