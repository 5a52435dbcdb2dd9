"""What every ``selfsup3d`` command shares: its argument parser and its error exit.

A command module's ``main(argv) -> int`` is wrapped by :func:`command`: a domain error (bad
input, a missing file, a service that answers an error) leaves as exit code 2 and one line
``selfsup3d NAME: reason`` on stderr, never a traceback. :class:`ArgumentParser` names an
unknown flag (``--calibration``) before it complains about a missing required one.

This module imports nothing beyond the standard library, so ``mapping``, ``service`` and
``trainer`` may all use it.
"""

from __future__ import annotations

import argparse
import functools
import re
import sys
from collections.abc import Callable, Mapping

__all__ = ["DOMAIN_ERRORS", "ArgumentParser", "CommandError", "command", "one_line"]

# Exceptions that mean "the input is wrong" rather than "the program is wrong". ValueError
# covers DatasetError, KittiFormatError and the checkpoint / model readers' errors.
DOMAIN_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError)

_MAX_CHARS = 400


class CommandError(Exception):
    """A command's own failure: ``message`` is printed as one line, ``code`` is the exit code."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


def one_line(exc: BaseException) -> str:
    """The reason of ``exc`` on one line (an OSError names its file; long text is cut)."""
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    text = " ".join(text.split())
    return text if len(text) <= _MAX_CHARS else text[: _MAX_CHARS - 1] + "…"


def command(
    prog: str,
    errors: Mapping[type[BaseException], int] | None = None,
    describe: Callable[[BaseException], str | None] | None = None,
) -> Callable[[Callable[..., int | None]], Callable[..., int]]:
    """Decorates ``main(argv)``: domain errors become one line on stderr and an exit code.

    Args:
        prog: the command as the user types it, e.g. ``"selfsup3d train"``.
        errors: more exception types and their exit codes (checked before
            :data:`DOMAIN_ERRORS`, which exit 2), e.g. ``{NonFiniteLossError: 1}``.
        describe: the line for an exception, where :func:`one_line` is not the best one
            (``None`` from it falls back to :func:`one_line`).
    """
    codes: list[tuple[type[BaseException], int]] = [
        *(errors or {}).items(),
        *((kind, 2) for kind in DOMAIN_ERRORS),
    ]
    caught: tuple[type[BaseException], ...] = (CommandError, *(kind for kind, _ in codes))

    def wrap(main: Callable[..., int | None]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return int(main(argv) or 0)
            except caught as exc:
                if isinstance(exc, CommandError):
                    code = exc.code
                else:
                    code = next(c for kind, c in codes if isinstance(exc, kind))
                line = (describe(exc) if describe else None) or one_line(exc)
                print(f"{prog}: {line}", file=sys.stderr)
                return code

        return run

    return wrap


_NEGATIVE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")


class ArgumentParser(argparse.ArgumentParser):
    """argparse that reports an unknown flag by name, before any missing required flag.

    Plain argparse checks required flags first, so ``--calibration F`` (for ``--calib F``)
    reports "the following arguments are required: --calib" and never names the typo.
    """

    def parse_known_args(self, args=None, namespace=None):
        argv = list(sys.argv[1:] if args is None else args)
        if not any(isinstance(a, argparse._SubParsersAction) for a in self._actions):
            for token in argv:
                if token == "--":
                    break
                if self._is_unknown_flag(token):
                    self.error(f"unrecognized argument: {token.split('=', 1)[0]}")
        return super().parse_known_args(argv, namespace)

    def _is_unknown_flag(self, token: str) -> bool:
        if len(token) < 2 or token[0] not in self.prefix_chars or _NEGATIVE_NUMBER.match(token):
            return False
        if " " in token:  # a value that starts with '-', as argparse treats it
            return False
        flag = token.split("=", 1)[0]
        known = self._option_string_actions
        if flag in known:
            return False
        if not token.startswith("--") and len(token) > 2 and token[:2] in known:
            return False  # -xVALUE
        if self.allow_abbrev and token.startswith("--"):
            return not any(option.startswith(flag) for option in known)
        return True
