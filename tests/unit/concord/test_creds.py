"""``concord creds --force`` replaces a credentials directory's set: no profile of the set it replaces outlives it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bus_config.transport.secure import identities, load_creds
from concord.cli.main import main


def _profiles(directory: Path) -> set[str]:
    return {p.stem for p in directory.glob("*.json5")} - {"router"}


def test_force_removes_the_profiles_the_new_set_has_not(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "creds"
    assert main(["creds", "--segments", "6", "--out", str(out)]) == 0
    assert _profiles(out) == set(identities(6))
    (out / "notes.txt").write_text("mine")  # a file of no set: --force leaves it
    capsys.readouterr()
    assert main(["creds", "--segments", "2", "--out", str(out)]) == 2  # not without --force
    assert _profiles(out) == set(identities(6))
    assert main(["creds", "--segments", "2", "--out", str(out), "--force"]) == 0
    assert _profiles(out) == set(identities(2)), sorted(_profiles(out))
    assert json.loads((out / "creds.json").read_text())["identities"] == identities(2)
    assert load_creds(out).segments == 2 and (out / "notes.txt").read_text() == "mine"
    err = capsys.readouterr().err
    assert "concord: note: --force: removed the earlier set's 4 profiles (seg3..seg6)" in err, err


def test_force_into_a_directory_of_no_set_writes_the_new_set_and_removes_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d"
    out.mkdir()
    (out / "seg9.json5").write_text("{}")  # not listed by any creds.json: not ours to remove
    assert main(["creds", "--segments", "1", "--out", str(out), "--force"]) == 0
    assert (out / "seg9.json5").read_text() == "{}" and load_creds(out).segments == 1
    assert "removed" not in capsys.readouterr().err


@pytest.mark.parametrize("identities", [["router", "seg1"], "seg12", [1, 2]])
def test_force_never_removes_the_new_sets_files_whatever_the_old_manifest_says(
        tmp_path: Path, identities: object, capsys: pytest.CaptureFixture[str]) -> None:
    """A hand-edited manifest: a list naming the router's profile, a string (not a list of names), numbers."""
    out = tmp_path / "creds"
    assert main(["creds", "--segments", "2", "--out", str(out)]) == 0
    manifest = json.loads((out / "creds.json").read_text())
    (out / "creds.json").write_text(json.dumps({**manifest, "identities": identities}))
    assert main(["creds", "--segments", "1", "--out", str(out), "--force"]) == 0
    assert load_creds(out).segments == 1 and (out / "router.json5").is_file()
    assert (out / "seg1.json5").is_file()
