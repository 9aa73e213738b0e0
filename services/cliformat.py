"""How every ``goalreach`` parser explains itself: defaults in the help, common options described once,
usage errors raised instead of printed, so that ``main`` can answer them as text or as JSON.

Every subparser of the ``goalreach`` parser is a :class:`Parser` (argparse builds subparsers of the parent's
class), so a package's ``cli.py`` gets all of this by calling ``add_parser`` as before. A service's own
``__main__`` parser (``goalreach service NAME --help``) uses :class:`Parser` directly.
"""

from __future__ import annotations

import argparse
import math
from typing import Any, NoReturn

from shared.exitcodes import ExitCode

# Options that mean the same in every subcommand; an option declared without help gets its text here.
COMMON_HELP = {
    "--json": 'print one JSON object on stdout instead of a table (errors too: {"error": {...}})',
    "--seed": "random seed: the same seed gives the same result",
    "--eval-seed": "seed of the evaluation set, apart from the training seed",
    "--profile": "parameter profile: a name (paper, planner_governed, ...) or a TOML file",
    "--terrain": "ground the simulated robot drives on",
    "--quiet": "no progress display on stderr",
    "--no-plots": "skip the PNG plots",
    "--log-level": "DEBUG, INFO, WARNING or ERROR",
    "--n-envs": "environments stepped together by the vectorized trainer",
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` to an option's help where there is a default worth showing.

    Left out where the help already names its default, for flags (off unless given), and for an unset
    default (None, an empty list), whose meaning the help text says in words. A description or epilog with
    line breaks keeps them (the examples stay one per line); one without is wrapped to the terminal.
    """

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if "\n" in text.strip():
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "default" in text.lower()
            or default is None
            or default is argparse.SUPPRESS
            or isinstance(default, bool)
            or default in ([], "", ())
            or (not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


class UsageError(SystemExit):
    """A command line argparse cannot parse; exits with :data:`ExitCode.USAGE` (2) when not caught."""

    def __init__(self, parser: argparse.ArgumentParser, message: str) -> None:
        super().__init__(ExitCode.USAGE)
        self.usage = parser.format_usage()
        self.message = f"{parser.prog}: error: {message}"


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` with :class:`HelpFormatter`, :data:`COMMON_HELP` and :class:`UsageError`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def add_argument(self, *args: Any, **kwargs: Any) -> argparse.Action:
        if kwargs.get("help") is None and args and args[0] in COMMON_HELP:
            kwargs["help"] = COMMON_HELP[args[0]]
        return super().add_argument(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(self, message)


def service_parser(prog: str, description: str | None) -> argparse.ArgumentParser:
    """A service's own parser (``python -m services.NAME``): this help format, argparse's usual errors
    (printed, exit 2), since nothing above it would print a :class:`UsageError`."""
    return argparse.ArgumentParser(prog=prog, description=description, formatter_class=HelpFormatter)


def finite(value: Any) -> Any:
    """``value`` with every non-finite float as None, through dicts, lists and tuples: JSON has no NaN or
    infinity, so results report them as null rather than emit invalid JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
