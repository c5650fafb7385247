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


def test_force_into_a_directory_of_no_set_is_refused_and_touches_nothing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``--force`` replaces a set of credentials; a directory without one (a run's, say) is not made a home for
    secrets, nor its mode changed."""
    out = tmp_path / "d"
    out.mkdir(mode=0o755)
    out.chmod(0o755)
    (out / "seg9.json5").write_text("{}")  # not listed by any creds.json
    assert main(["creds", "--segments", "1", "--out", str(out), "--force"]) == 2
    err = capsys.readouterr().err
    assert "holds no credentials (no creds.json" in err and err.count("\n") == 1, err
    assert [p.name for p in out.iterdir()] == ["seg9.json5"] and (out / "seg9.json5").read_text() == "{}"
    assert out.stat().st_mode & 0o777 == 0o755


def test_an_interrupted_set_leaves_no_file_of_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C while the set is written (here, at its fourth file): none of its files is left, nor the directory it
    made, so a second try needs no ``--force``; in a directory that was there, what else it held stays."""
    from bus_config.transport import secure

    real, calls = secure.write_private, []

    def interrupted(path: Path, text: str) -> None:
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt
        real(path, text)

    monkeypatch.setattr(secure, "write_private", interrupted)
    out = tmp_path / "creds"
    with pytest.raises(KeyboardInterrupt):
        secure.write_creds(out, "arm", 3)
    assert not out.exists() and len(calls) == 4
    kept = tmp_path / "kept"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        secure.write_creds(kept, "arm", 3)
    assert [p.name for p in kept.iterdir()] == ["notes.txt"]
    monkeypatch.setattr(secure, "write_private", real)
    assert main(["creds", "--segments", "3", "--out", str(out)]) == 0 and load_creds(out).segments == 3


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


def test_a_set_interrupted_while_its_tls_files_are_made_leaves_none(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C at openssl's second step, the CA's certificate written already (by a stand-in for openssl: the unit
    lane starts no process): neither it nor ``tls/`` is left."""
    import subprocess

    from bus_config.transport import secure

    steps: list[list[str]] = []

    def interrupted(argv: list[str], **_kwargs: object) -> subprocess.CompletedProcess:
        steps.append(argv)
        if len(steps) == 2:
            raise KeyboardInterrupt
        Path(argv[argv.index("-out") + 1]).write_text("a certificate")
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(secure.shutil, "which", lambda _name: "/usr/bin/openssl")
    monkeypatch.setattr(secure.subprocess, "run", interrupted)
    out = tmp_path / "creds"
    with pytest.raises(KeyboardInterrupt):
        secure.write_creds(out, "arm", 2, tls=True)
    assert len(steps) == 2 and not out.exists()


def test_a_force_that_fails_leaves_the_earlier_set_as_it_was(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The new set is written beside the old and moved in whole: ``--force --tls`` without openssl is refused and
    the earlier set, every file of it, still loads; a set asked for deep in new directories leaves none of them."""
    from bus_config.transport import secure

    out = tmp_path / "creds"
    assert main(["creds", "--segments", "4", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    monkeypatch.setattr(secure.shutil, "which", lambda _name: None)
    assert main(["creds", "--segments", "2", "--out", str(out), "--force", "--tls"]) == 2
    assert "openssl is not installed" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before and load_creds(out).segments == 4
    assert main(["creds", "--segments", "2", "--out", str(tmp_path / "x" / "y" / "z"), "--tls"]) == 2
    assert not (tmp_path / "x").exists()


def test_every_path_a_profile_names_is_a_file_of_the_set_in_its_place(tmp_path: Path,
                                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The set is written in a staging directory and moved in: the profiles name the files where they end up
    (a stand-in for openssl makes the TLS files: the unit lane starts no process)."""
    import subprocess

    from bus_config.transport import secure

    def openssl(argv: list[str], **_kwargs: object) -> subprocess.CompletedProcess:
        for flag in ("-out", "-keyout"):
            if flag in argv:
                Path(argv[argv.index(flag) + 1]).write_text("pem")
        return subprocess.CompletedProcess(argv, 0, "", "")

    monkeypatch.setattr(secure.shutil, "which", lambda _name: "/usr/bin/openssl")
    monkeypatch.setattr(secure.subprocess, "run", openssl)
    out = tmp_path / "creds"
    creds = secure.write_creds(out, "arm", 2, tls=True)
    tls = creds.tls
    assert tls is not None
    named = {p for f in out.glob("*.json5") for p in secure._absolute_paths(f)}
    assert named == {str(creds.dictionary), str(tls.ca), str(tls.certificate), str(tls.private_key)}
    assert all(Path(p).is_file() for p in named) and sorted(p.name for p in out.iterdir() if p.is_dir()) == ["tls"]


@pytest.mark.parametrize("at", [1, 3, 5])
def test_a_set_interrupted_while_it_is_moved_in_does_not_load_and_force_makes_a_whole_one(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], at: int) -> None:
    """The earlier manifest is put aside first and the new one comes last: a Ctrl-C before the first move leaves the
    earlier set; one between two later moves leaves a set that nothing loads (where a mix of old and new passwords
    had loaded), and ``--force`` then writes a whole one, removing the earlier set's profiles the new one lacks."""
    import os

    from bus_config.transport import secure

    out = tmp_path / "creds"
    assert main(["creds", "--segments", "4", "--out", str(out)]) == 0
    real, moves = os.replace, []

    def interrupted(src: object, dst: object) -> None:
        moves.append(dst)
        if len(moves) == at:
            raise KeyboardInterrupt
        real(src, dst)  # type: ignore[arg-type]

    monkeypatch.setattr(secure.os, "replace", interrupted)
    assert main(["creds", "--segments", "2", "--out", str(out), "--force"]) == 130  # concord: interrupted
    monkeypatch.setattr(secure.os, "replace", real)
    if at == 1:  # before the earlier manifest was put aside: the earlier set as it was
        assert load_creds(out).segments == 4
    else:
        with pytest.raises(ValueError, match="not a credentials directory"):
            load_creds(out)
    assert not list(out.glob(".creds-*"))
    capsys.readouterr()
    assert main(["creds", "--segments", "2", "--out", str(out), "--force"]) == 0
    assert load_creds(out).segments == 2 and _profiles(out) == set(identities(2))
    assert not (out / "creds.json.earlier").exists()  # a whole set moved in leaves no earlier manifest


def test_a_whole_set_moved_in_leaves_no_earlier_manifest_for_the_next_force(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """4, then 2 with --force (which removes seg3's and seg4's profiles and says so), then 2 again: the second force
    has no earlier set's extra profiles to remove, and says none (a manifest put aside and left would name them)."""
    out = tmp_path / "creds"
    assert main(["creds", "--segments", "4", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main(["creds", "--segments", "2", "--out", str(out), "--force"]) == 0
    assert "removed the earlier set's 2 profiles" in capsys.readouterr().err
    assert not (out / "creds.json.earlier").exists() and _profiles(out) == set(identities(2))
    assert main(["creds", "--segments", "2", "--out", str(out), "--force"]) == 0
    assert "removed the earlier set" not in capsys.readouterr().err
    assert not (out / "creds.json.earlier").exists() and load_creds(out).segments == 2


def test_a_killed_sets_staging_directory_is_removed_by_the_next(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """SIGKILL leaves the hidden staging directory, secrets and all: the next ``concord creds`` removes it and says
    so, where it had refused a directory that looked empty."""
    out = tmp_path / "creds"
    (out / ".creds-x1y2").mkdir(parents=True)
    (out / ".creds-x1y2" / "dictionary.txt").write_text("seg1:secret\n")
    assert main(["creds", "--segments", "1", "--out", str(out)]) == 0
    assert "removed .creds-x1y2, the staging directory of a set interrupted before" in capsys.readouterr().err
    assert load_creds(out).segments == 1 and not (out / ".creds-x1y2").exists()
