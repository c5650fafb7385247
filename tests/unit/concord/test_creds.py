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


# ---------------------------------------------------------------------- edges


def test_tls_hosts_are_the_defaults_then_each_extra_once() -> None:
    from concord.cli.creds import tls_hosts

    assert tls_hosts(["router.lan", "localhost", "router.lan"]) == ["localhost", "127.0.0.1", "router.lan"]


def test_force_never_removes_a_file_outside_the_directory_a_manifest_names(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An identity in an edited manifest that is no identity's name (a path) is not removed."""
    out = tmp_path / "creds"
    assert main(["creds", "--segments", "1", "--out", str(out)]) == 0
    manifest = json.loads((out / "creds.json").read_text())
    (out / "creds.json").write_text(json.dumps({**manifest, "identities": ["../victim"]}))
    (tmp_path / "victim.json5").write_text("mine")
    assert main(["creds", "--segments", "1", "--out", str(out), "--force"]) == 0
    assert (tmp_path / "victim.json5").read_text() == "mine"


def test_out_must_be_a_directory_and_an_empty_one_needs_no_force(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "file").write_text("")
    assert main(["creds", "--segments", "1", "--out", str(tmp_path / "file")]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["creds", "--segments", "1", "--out", str(tmp_path / "empty")]) == 0
    assert load_creds(tmp_path / "empty").segments == 1


def test_a_given_creds_directory_must_fit_the_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``concord up --secure --creds DIR``: for this robot, at least the run's segments, TLS and --bridge when the
    run asks for them; enough segments is enough (3 for 3), and every segment of the run gets its profile."""
    from concord.cli.creds import secure_launch
    from concord.config import ConfigError

    out = tmp_path / "creds"
    assert main(["creds", "--segments", "3", "--out", str(out)]) == 0
    launch, info = secure_launch(tmp_path, 3, "arm", creds_dir=str(out))
    assert {f"seg{i}" for i in (1, 2, 3)} <= set(launch["profiles"]) and info["tls"] is False
    for kwargs, field in (({"segments": 4, "robot": "arm"}, "--creds"), ({"segments": 2, "robot": "other"}, "--creds"),
                          ({"segments": 2, "robot": "arm", "tls": True}, "--tls"),
                          ({"segments": 2, "robot": "arm", "bridge": True}, "--repair bridge")):
        with pytest.raises(ConfigError) as err:
            secure_launch(tmp_path, creds_dir=str(out), **kwargs)  # type: ignore[arg-type]
        assert err.value.field == field, str(err.value)


def test_a_creds_directory_readable_by_the_group_is_warned_of(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    from concord.cli.creds import secure_launch

    out = tmp_path / "creds"
    assert main(["creds", "--segments", "1", "--out", str(out)]) == 0
    capsys.readouterr()
    (out / "seg1.json5").chmod(0o640)
    secure_launch(tmp_path, 1, "arm", creds_dir=str(out))
    assert "seg1.json5 can be read by other users" in capsys.readouterr().err
