"""The project's own errors, and the entry-point wrapper that turns them into one `error:` line.

Every command's `__main__` runs through `run_command`: an error of the project's own (a `MagnifiedError`:
a bad config, a damaged file, a refused message, ...) or of the OS (a missing file, a port in use, a path
that is a file) prints `error: <what>, <where>` on stderr and exits with 2; `--debug` shows the traceback
instead. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence


class MagnifiedError(Exception):
    """An error a user can act on; its message says what went wrong and names the file, key or endpoint."""


USER_ERRORS = (MagnifiedError, OSError)
DEBUG_HELP = "show the full traceback of an error instead of the one-line message"


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """The --debug flag every command takes (read by `run_command`)."""
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)


def error_line(e: BaseException) -> str:
    """`error: <message>`; an OSError without its file name gets the name added."""
    text = str(e)
    if isinstance(e, OSError) and e.filename and str(e.filename) not in text:
        text = f"{text}, {e.filename}"
    return f"error: {text}"


def run_command(main: Callable[[list[str] | None], int], argv: Sequence[str] | None = None) -> int:
    """main(argv)'s exit code; the project's own and the OS's errors become one line and exit code 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    try:
        return int(main(args) or 0)
    except USER_ERRORS as e:
        if debug:
            raise
        print(error_line(e), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted", file=sys.stderr)
        return 130
