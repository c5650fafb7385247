"""A process's command-line flags: bad input, typed or from the environment, is one line and exit 2."""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Sequence
from typing import Any, NoReturn

from bus_config.defaults import EXIT_BAD_INPUT, RUN_PARAMS, param_problem
from bus_config.node.text import flag_hints

#: the metavar of a point's flag (``--target``): its two or three coordinates, read as one, where argparse would
#: show any number of them as ``X [X ...]``
POINT_METAVAR = "X Y [Z]"


class PointHelpFormatter(argparse.HelpFormatter):
    """argparse's help, a point's flag (metavar :data:`POINT_METAVAR`) shown as ``--target X Y [Z]``."""

    def _format_args(self, action: argparse.Action, default_metavar: str) -> str:
        if action.metavar == POINT_METAVAR:
            return POINT_METAVAR
        return super()._format_args(action, default_metavar)


_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")  # :class:`plant.core.PlantCore` -> plant.core.PlantCore


def plain_text(doc: str) -> str:
    """A docstring's reStructuredText as plain text for a terminal: roles and literals without their marks."""
    return _ROLE.sub(r"\1", doc).replace("``", "")


class ProcessArgumentParser(argparse.ArgumentParser):
    """A process's flags: bad input, on the command line or in the environment variable behind a
    default, is one line on stderr and exit 2 (no usage dump, no traceback).

    Defaults are given as strings (:meth:`env`), so argparse converts them with the flag's
    ``type`` like a command-line value; their ``choices`` are checked here too.  An error in a
    value that came from the environment names the variable (:meth:`origin`), not only the flag.
    ``name``: how an error names the process, ``<name>: error: ...`` (default: ``prog``).
    """

    def __init__(self, *args: Any, name: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", PointHelpFormatter)
        if kwargs.get("description"):  # a module's docstring line: --help shows it as text, not as markup
            kwargs["description"] = plain_text(kwargs["description"])
        super().__init__(*args, **kwargs)
        self.name = name or self.prog
        self.env_of: dict[str, str] = {}  # flag -> the environment variable behind its default
        self._given: list[str] = []  # the command line's option words, as typed (maybe abbreviated)

    def env(self, flag: str, var: str, default: str | None = None) -> str | None:
        """The default of ``flag``: ``$var`` if set and not empty, else ``default``."""
        self.env_of[flag] = var
        return os.environ.get(var) or default

    def add_params(self, *names: str) -> None:
        """The run parameters ``names`` as flags, each with its environment variable and default
        (``bus_config.defaults.RUN_PARAMS``, the one table behind every process and scenario)."""
        for name in names:
            param = RUN_PARAMS[name]
            kind = {"choices": param.choices} if param.choices else {"type": type(param.default)}
            self.add_argument(param.flag, default=self.env(param.flag, param.env, str(param.default)),
                              help=f"{param.help} (env {param.env}; default %(default)s)", **kind)

    def check_params(self, args: argparse.Namespace, *names: str) -> str | None:
        """The first bad run parameter among ``names``, as one line naming the flag or its variable."""
        for name in names:
            problem = param_problem(name, getattr(args, name))
            if problem:
                return f"{self.origin(RUN_PARAMS[name].flag)}: {problem}"
        return None

    def given(self, flag: str) -> bool:
        """Whether ``flag`` was given: typed on the command line, or its variable set (not empty)."""
        var = self.env_of.get(flag)
        return any(flag.startswith(word) for word in self._given) or bool(var and os.environ.get(var))

    def origin(self, flag: str) -> str:
        """How an error names ``flag``'s value: the flag, or the variable it came from."""
        var = self.env_of.get(flag)
        typed = any(flag.startswith(word) for word in self._given)
        if var is None or typed or not os.environ.get(var):
            return flag
        return f"{var}={os.environ[var][:40]!r} (environment, for {flag})"

    def error(self, message: str) -> NoReturn:
        # a run parameter this process does not take is another's (--cmd-timeout is the plant's), not a misspelling
        others = {p.flag: f"another process, not of {self.name}" for p in RUN_PARAMS.values()}
        message = flag_hints(message, list(self._option_string_actions), self._given, others)
        named = re.match(r"argument ([-\w/]+): ", message)  # argparse names a flag as "-x/--xx"
        if named:
            for flag in named.group(1).split("/"):
                if self.origin(flag) != flag:  # the bad value came from the environment
                    message = f"{self.origin(flag)}: {message[named.end():]}"
                    break
        self.exit(EXIT_BAD_INPUT, f"{self.name}: error: {message}\n")

    def parse_args(self, args: Sequence[str] | None = None,  # type: ignore[override]
                   namespace: argparse.Namespace | None = None) -> argparse.Namespace:
        words = list(sys.argv[1:] if args is None else args)
        self._given = [w.split("=", 1)[0] for w in words if w.startswith("--") and len(w) > 2]
        parsed = super().parse_args(words, namespace)
        for action in self._actions:
            value = getattr(parsed, action.dest, None)
            if action.choices is not None and value is not None and value not in action.choices:
                self.error(f"argument {'/'.join(action.option_strings)}: invalid choice: {value!r} "
                           f"(choose from {', '.join(map(str, action.choices))})")
        return parsed
