"""A process's flags (bus_config/node/args.py) and the one rule per run parameter (bus_config/defaults.py).

Bad input, typed or from the environment variable behind a default, is one line on stderr and exit 2;
an error in a value that came from the environment names the variable.
"""

from __future__ import annotations

import argparse
import math

import pytest

from bus_config import defaults as D
from bus_config.defaults import RUN_PARAMS, param_problem
from bus_config.node.args import ProcessArgumentParser


def parser(*names: str) -> ProcessArgumentParser:
    p = ProcessArgumentParser(prog="proc")
    p.add_params(*names)
    return p


def refused(p: ProcessArgumentParser, argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """The one line a refused command line prints (exit 2)."""
    with pytest.raises(SystemExit) as info:
        p.parse_args(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "usage" not in err and "Traceback" not in err, err
    return err.strip()


@pytest.fixture(autouse=True)
def no_concord_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for param in RUN_PARAMS.values():
        monkeypatch.delenv(param.env, raising=False)


def test_each_param_is_a_flag_with_its_variable_and_default() -> None:
    names = tuple(RUN_PARAMS)
    args = parser(*names).parse_args([])
    for name, param in RUN_PARAMS.items():
        assert getattr(args, name) == param.default and type(getattr(args, name)) is type(param.default)
        assert param.flag == "--" + name.replace("_", "-") and param.env.startswith("CONCORD_")
    text = " ".join(parser(*names).format_help().split())
    assert f"(env CONCORD_GAIN; default {D.GAIN})" in text and f"(env CONCORD_MODE; default {D.MODE})" in text


def test_the_environment_sets_a_default_and_the_command_line_wins(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONCORD_GAIN", "2.5")
    monkeypatch.setenv("CONCORD_SEGMENTS", "7")
    monkeypatch.setenv("CONCORD_MODE", "realtime")
    p = parser("gain", "segments", "mode")  # defaults are read when the flags are declared
    args = p.parse_args([])
    assert (args.gain, args.segments, args.mode) == (2.5, 7, "realtime")
    assert p.parse_args(["--gain", "1.5", "--segments=3", "--mode", "lockstep"]).gain == 1.5
    monkeypatch.setenv("CONCORD_GAIN", "")  # empty: as if unset
    assert parser("gain").parse_args([]).gain == D.GAIN


def test_a_bad_value_from_the_environment_names_the_variable(monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("CONCORD_SEGMENTS", "five")
    line = refused(parser("segments"), [], capsys)
    assert line.startswith("proc: error: CONCORD_SEGMENTS='five' (environment, for --segments): invalid int value")
    assert parser("segments").parse_args(["--segments", "4"]).segments == 4  # typed: the variable is not read


def test_a_bad_choice_from_the_environment_names_the_variable(monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("CONCORD_INTEGRATOR", "leapfrog")
    line = refused(parser("integrator"), [], capsys)
    assert "CONCORD_INTEGRATOR='leapfrog' (environment, for --integrator)" in line
    assert "invalid choice: 'leapfrog' (choose from euler, rk4)" in line


def test_a_bad_typed_value_names_only_the_flag(monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("CONCORD_GAIN", "abc")
    line = refused(parser("gain"), ["--gain", "xyz"], capsys)
    assert "argument --gain: invalid float value: 'xyz'" in line and "CONCORD_GAIN" not in line
    line = refused(parser("mode"), ["--mode", "fast"], capsys)
    assert "argument --mode: invalid choice: 'fast'" in line


def test_an_error_names_the_process_as_told(capsys: pytest.CaptureFixture[str]) -> None:
    """``name``: how the one line names the process (the bench's processes: ``bench_bare``), not its ``prog``."""
    p = ProcessArgumentParser(prog="python -m some.module", name="some_process")
    p.add_argument("--count", type=int)
    assert refused(p, ["--count", "x"], capsys).startswith("some_process: error: argument --count: invalid int")
    assert "usage: python -m some.module" in p.format_usage()


def test_check_params_names_the_flag_or_its_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CONCORD_DT", "-0.01")
    p = parser("dt", "gain")
    args = p.parse_args([])
    assert p.check_params(args, "gain", "dt") == \
        "CONCORD_DT='-0.01' (environment, for --dt): must be a finite number > 0"
    args = p.parse_args(["--dt", "20"])
    assert p.check_params(args, "dt") == f"--dt: must be <= {D.MAX_DT:g}"
    args = p.parse_args(["--d", "20"])  # an abbreviation argparse takes counts as typed
    assert p.check_params(args, "dt") == f"--dt: must be <= {D.MAX_DT:g}"
    assert p.check_params(p.parse_args(["--dt", "0.01"]), "dt", "gain") is None


def test_env_records_the_variable_behind_a_hand_made_flag(monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("CONCORD_RESULT_X", "out.json")
    p = ProcessArgumentParser(prog="proc")
    p.add_argument("--result", default=p.env("--result", "CONCORD_RESULT_X"))
    p.add_argument("--count", type=int, default=p.env("--count", "CONCORD_COUNT_X", "3"))
    args = p.parse_args([])
    assert (args.result, args.count) == ("out.json", 3)
    assert p.origin("--result") == "CONCORD_RESULT_X='out.json' (environment, for --result)"
    assert p.origin("--count") == "--count"  # its variable is not set: the default is the flag's own
    monkeypatch.setenv("CONCORD_COUNT_X", "x" * 100)
    p2 = ProcessArgumentParser(prog="proc")
    p2.add_argument("--count", type=int, default=p2.env("--count", "CONCORD_COUNT_X", "3"))
    line = refused(p2, [], capsys)
    assert f"CONCORD_COUNT_X={'x' * 40!r} (environment, for --count)" in line  # a long value is cut


# ======================================================================= the rule per parameter


@pytest.mark.parametrize(("name", "value", "problem"), [
    ("segments", 1, None), ("segments", D.MAX_SEGMENTS, None),
    ("segments", 0, f"must be between 1 and {D.MAX_SEGMENTS}"),
    ("segments", D.MAX_SEGMENTS + 1, f"must be between 1 and {D.MAX_SEGMENTS}"),
    ("segments", 2.0, "expected an integer"), ("segments", True, "expected an integer"),
    ("segments", "5", "expected an integer"),
    ("gain", D.MAX_GAIN, None), ("gain", D.MAX_GAIN * (1 + 1e-15), f"must be <= {D.MAX_GAIN:g}"),
    ("gain", 5e-324, None), ("gain", 0.0, "must be a finite number > 0"), ("gain", -1, "must be a finite number > 0"),
    ("gain", math.nan, "must be a finite number"), ("gain", math.inf, "must be a finite number"),
    ("gain", 10**400, "must be a finite number"), ("gain", True, "expected a number"),
    ("gain", "1", "expected a number"), ("gain", None, "expected a number"),
    ("dt", D.MAX_DT, None), ("dt", D.MAX_DT + 1e-9, f"must be <= {D.MAX_DT:g}"),
    ("rate", D.MAX_RATE, None), ("rate", 2 * D.MAX_RATE, f"must be <= {D.MAX_RATE:g}"),
    ("time_scale", D.MAX_TIME_SCALE * 2, f"must be <= {D.MAX_TIME_SCALE:g}"),
    ("segment_length", D.MAX_SEGMENT_LENGTH * 2, f"must be <= {D.MAX_SEGMENT_LENGTH:g}"),
    ("duration", 1e300, None), ("start_timeout", 1e-9, None), ("claim_hold", 0, "must be a finite number > 0"),
    ("start_timeout", D.MAX_START_TIMEOUT, None),
    ("start_timeout", 1e300, f"must be <= {D.MAX_START_TIMEOUT:g}"),
    ("cmd_timeout", D.MAX_CMD_TIMEOUT, None), ("cmd_timeout", 1e300, f"must be <= {D.MAX_CMD_TIMEOUT:g}"),
    ("stale", D.MAX_STALE, None), ("stale", 1e300, f"must be <= {D.MAX_STALE:g}"),
    ("claim_hold", D.MAX_CLAIM_HOLD, None), ("claim_hold", 1e300, f"must be <= {D.MAX_CLAIM_HOLD:g}"),
    ("init_bend", 0.0, None), ("init_bend", -6.28, None), ("init_bend", 2 * math.pi, "must lie in (-2 pi, 2 pi)"),
    ("init_bend", -2 * math.pi, "must lie in (-2 pi, 2 pi)"), ("init_bend", math.nan, "must be a finite number"),
    ("mode", "realtime", None), ("mode", "fast", "must be one of lockstep, realtime"),
    ("integrator", "rk4", None), ("integrator", "RK4", "must be one of euler, rk4"),
    ("rt_priority", 0, None), ("rt_priority", 1, None), ("rt_priority", D.MAX_RT_PRIORITY, None),
    ("rt_priority", D.MAX_RT_PRIORITY + 1, f"must be between 0 and {D.MAX_RT_PRIORITY}"),
    ("rt_priority", -1, f"must be between 0 and {D.MAX_RT_PRIORITY}"),
    ("rt_priority", 10.0, "expected an integer"), ("rt_priority", True, "expected an integer"),
])
def test_param_problem(name: str, value: object, problem: str | None) -> None:
    assert param_problem(name, value) == problem


def test_every_default_passes_its_own_rule() -> None:
    for name, param in RUN_PARAMS.items():
        assert param_problem(name, param.default) is None, name


# ======================================================================= a process's own flag: --index


def test_the_agent_s_index_argument(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from segment_agent.process import build_parser, main

    monkeypatch.delenv("SEGMENT_INDEX", raising=False)
    assert build_parser().parse_args(["--index", "auto"]).index == "auto"
    assert build_parser().parse_args(["--index", " AUTO "]).index == "auto"
    assert build_parser().parse_args(["--index", "3"]).index == 3
    assert build_parser().parse_args(["--index", str(D.MAX_SEGMENTS)]).index == D.MAX_SEGMENTS
    for bad in ("0", "x", str(D.MAX_SEGMENTS + 1), "-2"):
        line = refused(build_parser(), ["--index", bad], capsys)
        assert "argument --index" in line
    assert main(["--connect", "tcp/127.0.0.1:1"]) == 2  # no index anywhere: refused before any bus opens
    assert "--index: required" in capsys.readouterr().err
    monkeypatch.setenv("SEGMENT_INDEX", "auto")
    assert build_parser().parse_args([]).index == "auto"
    monkeypatch.setenv("SEGMENT_INDEX", "3")
    assert build_parser().parse_args([]).index == 3
    monkeypatch.setenv("SEGMENT_INDEX", "zero")
    line = refused(build_parser(), [], capsys)
    assert "SEGMENT_INDEX='zero' (environment, for --index)" in line


def test_given_sees_a_typed_flag_however_written_and_its_variable(monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """``given(flag)``: typed (in full, abbreviated, or as ``--flag=value``) or its variable set and not empty;
    a bare ``--`` is no flag (it would otherwise be the prefix of every one, and a bad value from the environment
    would be put down to the command line)."""
    p = parser("gain", "segments")
    p.parse_args(["--gain=1.5"])
    assert p.given("--gain") and not p.given("--segments")
    p.parse_args(["--seg", "3"])  # argparse's abbreviation
    assert p.given("--segments") and not p.given("--gain")
    monkeypatch.setenv("CONCORD_GAIN", "abc")
    assert refused(parser("gain"), ["--"], capsys).startswith("proc: error: CONCORD_GAIN='abc' (environment")
    monkeypatch.delenv("CONCORD_GAIN")
    monkeypatch.setenv("CONCORD_SEGMENTS", "4")
    p.parse_args([])
    assert p.given("--segments") and not p.given("--gain")
    monkeypatch.setenv("CONCORD_SEGMENTS", "")
    assert not p.given("--segments")


@pytest.mark.parametrize("module", ["concord.analysis.theory", "concord.analysis.domain", "concord.bench.bus",
                                    "bus_config.wire.gen", "concord.bench.wake", "concord.bench.bare"])
def test_every_python_m_tool_refuses_an_unknown_flag_in_one_line(module: str,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The modules docs/results.md and the benchmarks run with ``python -m`` answer bad flags as the processes do."""
    import importlib

    main = importlib.import_module(module).main
    with pytest.raises(SystemExit) as info:
        main(["--no-such-flag"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "usage" not in err and ": error: " in err, err  # a required flag first, if any


def test_a_point_flag_reads_as_its_two_or_three_coordinates_in_usage_and_help() -> None:
    """``--target X Y [Z]``, not argparse's ``X [X ...]``, in a usage long enough to wrap too; other flags as
    argparse shows them."""
    from bus_config.node.args import POINT_METAVAR

    p = ProcessArgumentParser(prog="python -m some.module")
    for k in range(12):
        p.add_argument(f"--flag-number-{k}", metavar="VALUE")
    p.add_argument("--target", type=float, nargs="+", metavar=POINT_METAVAR)
    p.add_argument("--many", type=float, nargs="+")
    usage, text = p.format_usage(), p.format_help()
    assert "[--target X Y [Z]]" in usage and "\n  --target X Y [Z]\n" in text
    assert "--many MANY [MANY ...]" in text
    assert p.parse_args(["--target", "1", "2"]).target == [1.0, 2.0]


@pytest.mark.parametrize("command", ["sim", "up", "gains"])
def test_concords_target_reads_as_a_point_in_every_run_commands_help(command: str) -> None:
    from concord.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse.Action) and a.dest == "command")
    text = sub.choices[command].format_help()  # type: ignore[index]
    assert "[--target X Y [Z]]" in text and "X [X ...]" not in text


@pytest.mark.parametrize("module", ["plant.process", "segment_agent.process", "tip_leader.process",
                                    "recorder.process", "bus_config.transport.router"])
def test_a_process_help_shows_its_docstring_as_text_not_markup(module: str) -> None:
    """``python -m plant --help`` began "``python -m plant``: the plant, :class:`plant.core.PlantCore`": the roles
    and literal marks are taken off, the names kept."""
    import importlib

    from bus_config.node.args import plain_text

    doc = importlib.import_module(module).__doc__
    assert doc is not None
    first = doc.splitlines()[0]
    shown = ProcessArgumentParser(prog="p", description=first).format_help()
    for mark in ("``", ":class:`", ":func:`", ":mod:`"):
        assert mark not in shown, shown
    assert " ".join(plain_text(first).split()) in " ".join(shown.split())  # argparse wraps its lines
    assert plain_text(":class:`plant.core.PlantCore` and ``python -m plant``, :func:`~a.b`") == \
        "plant.core.PlantCore and python -m plant, a.b"


def test_a_misspelt_flag_is_told_the_flag_it_is_near(capsys: pytest.CaptureFixture[str]) -> None:
    line = refused(parser("gain", "dt"), ["--gian", "2"], capsys)
    assert line == "proc: error: unrecognized arguments: --gian 2 (did you mean --gain?)"


def test_a_run_parameter_another_process_takes_is_named_so_not_taken_for_a_misspelling(
        capsys: pytest.CaptureFixture[str]) -> None:
    """An agent given the plant's --cmd-timeout was asked whether it meant --claim-timeout: a flag of the run
    parameters (RUN_PARAMS) that this process lacks is said to be another process's."""
    line = refused(parser("gain", "dt"), ["--cmd-timeout", "1"], capsys)
    assert line == ("proc: error: unrecognized arguments: --cmd-timeout 1 (--cmd-timeout is a flag of another "
                    "process, not of proc)"), line
