"""Bad input and how every command reports a failure: :class:`CrgnavError`, and
:func:`report_errors`, the one policy that turns an exception into one line on stderr and an
exit status (bad input 2, Ctrl-C 130, a bug in crgnav 70)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable


class CrgnavError(Exception):
    """A problem with the user's input (path, file, config): reported, never a traceback."""


def report_errors(prog: str, body: Callable[[], int], debug: bool = False, interrupted: str = "interrupted") -> int:
    """Run ``body`` and return its exit status, every failure as one line on stderr (the
    policy of the module docstring): bad input 2, Ctrl-C 130 (``prog: interrupted``), a bug
    in crgnav 70 (its traceback with ``debug``). The experiment scripts end the same way."""
    prefix = f"{prog}: error:"
    try:
        return body()
    except KeyboardInterrupt:
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # ``toolkit inspect X | head``: the reader left, nothing is wrong
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:
        if debug:
            raise
        if isinstance(exc, CrgnavError):
            print(f"{prefix} {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError):
            print(f"{prefix} {os_error_line(exc)}", file=sys.stderr)
            return 2
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
        print(f"{prefix} internal error {type(exc).__name__}: {first} (a bug in crgnav; rerun with "
              f"--debug or CRGNAV_DEBUG=1 for the traceback)", file=sys.stderr)
        return 70


def os_error_line(exc: OSError) -> str:
    """``PATH: reason`` for an OSError (disk full, permission denied, a folder given as a file),
    on one line (HDF5's messages run over several)."""
    text = " ".join(str(exc).split())
    reason = " ".join(str(exc.strerror).split()) if exc.strerror else (text[:200] or type(exc).__name__)
    return f"{exc.filename}: {reason}" if exc.filename is not None else reason
