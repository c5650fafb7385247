"""The processes' log level (bus_config/node/logs.py): what a launcher refuses of ``CONCORD_LOG``, and the level a
process takes of it."""

from __future__ import annotations

import logging

import pytest

from bus_config.node.logs import ENV_LOG, LOG_LEVELS, log_level_problem, setup_logging


@pytest.mark.parametrize("environ", [{}, {ENV_LOG: ""}, {ENV_LOG: "debug"}, {ENV_LOG: "Warning"},
                                     *({ENV_LOG: level} for level in LOG_LEVELS)])
def test_unset_empty_or_a_level_in_any_case_is_no_problem(environ: dict[str, str]) -> None:
    assert log_level_problem(environ) is None


@pytest.mark.parametrize("value", ["bogus", "10", "INFO ", "x" * 100])
def test_anything_else_is_named_with_the_levels_to_use(value: str) -> None:
    problem = log_level_problem({ENV_LOG: value})
    assert problem is not None and problem.startswith(f"{ENV_LOG}={value[:20]!r} ")
    assert all(level in problem for level in LOG_LEVELS) and "\n" not in problem


@pytest.mark.parametrize(("value", "level"), [("", logging.INFO), ("debug", logging.DEBUG),
                                              ("ERROR", logging.ERROR)])
def test_a_process_logs_at_the_level_asked_and_at_info_when_none_is(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], value: str, level: int) -> None:
    """An empty ``CONCORD_LOG`` is none, as the launchers read it: INFO with no warning of a bad level."""
    root = logging.getLogger()
    handlers, kept_level = root.handlers[:], root.level
    monkeypatch.setenv(ENV_LOG, value)
    monkeypatch.delenv("CONCORD_PARENT_PID", raising=False)
    try:
        setup_logging("test-node")
        assert root.level == level
        assert "is not a level" not in capsys.readouterr().err
    finally:
        root.handlers[:] = handlers
        root.setLevel(kept_level)
