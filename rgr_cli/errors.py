"""One-line error reporting for the command-line scripts."""

from __future__ import annotations

import contextlib
import io
import re
import sys
from collections.abc import Callable, Sequence
from typing import TypeVar

T = TypeVar("T")


class CLIError(Exception):
    """A user-facing failure: the script prints ``error: <message>`` on one line and exits with status 2."""


_BOX = re.compile(r"[\u2500-\u257f]")


def _first_paragraph(text: str) -> str:
    """Condense a tyro error box (title, message, separator, help hint) to its message on one line."""
    lines = [_BOX.sub("", line).strip() for line in text.splitlines()]
    body: list[str] = []
    for line in lines[1:] if len(lines) > 1 else lines:
        if not line:
            if body:
                break
            continue
        if line.startswith("For full helptext"):
            break
        body.append(line)
    return " ".join(body) or text.strip().replace("\n", " ")


def parse_cli(parse: Callable[[Sequence[str]], T], argv: Sequence[str]) -> T:
    """Run a tyro parser, turning its multi-line error box into a :class:`CLIError`.

    ``--help`` goes to stdout untouched and exits 0 as usual.
    """
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return parse(argv)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise CLIError(_first_paragraph(captured.getvalue())) from None
        raise


def exit_on_error(main: Callable[[], int | None]) -> None:
    """Call ``main`` and exit with its status; a :class:`CLIError` becomes one line on stderr, status 2."""
    try:
        status = main()
    except CLIError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)
    sys.exit(status or 0)
