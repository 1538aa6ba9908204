"""The errors swarmlink raises for bad input, one base class for all of them.

Every *expected* failure — a wrong scenario value, a malformed log, a corrupt packet, a
run directory that would be overwritten — raises a :class:`SwarmlinkError` whose
message is one line that says what is wrong and where. The command line prints that
line (``error: …``) and exits with status 2; anything else is a bug, reported with
where its traceback was written (see :mod:`swarmlink.cli`).
"""

from __future__ import annotations

__all__ = [
    "LogError",
    "RunDirError",
    "ScriptError",
    "SwarmlinkError",
    "SwarmlinkWarning",
    "SweepError",
    "describe_exception",
    "one_line",
]


class SwarmlinkError(Exception):
    """Bad input that swarmlink detected; ``str(exc)`` is one line for the user."""


class LogError(SwarmlinkError, ValueError):
    """Logs that cannot be analysed at all (no logs in a folder, not a folder, …).

    Problems of single lines are warnings (:class:`swarmlink.logs.readers.LogWarning`),
    never this: the rest of the file is still read.
    """


class RunDirError(SwarmlinkError, ValueError):
    """A run directory that cannot be written (it holds another run, it is a file, …)."""


class SweepError(SwarmlinkError, ValueError):
    """A sweep or tuning spec that cannot be loaded, or a sweep folder that cannot be used."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(one_line(message).split()))


class SwarmlinkWarning(UserWarning):
    """Something the user should know that does not stop the command (shown as a
    ``warning:`` line by the command line)."""


class ScriptError(SwarmlinkError, RuntimeError):
    """A user script (``mode = "script"``) that failed while the run was going.

    The message is one line naming the script, the robot, the simulated time and what
    the script raised (the original exception is the ``__cause__``).
    """

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(one_line(message).split()))


def describe_exception(exc: BaseException) -> str:
    """``Type: message`` of any exception, even one whose ``__str__`` raises."""
    try:
        text = str(exc)
    except Exception:
        text = "(its message cannot be shown)"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def one_line(text: str) -> str:
    """``text`` with line breaks and other unprintable characters escaped (one line)."""
    text = str(text)
    if text.isprintable():
        return text
    out = []
    for ch in text:
        if ch.isprintable():
            out.append(ch)
        elif ch in "\n\r\t":
            out.append(" ")
        else:
            code = ord(ch)
            out.append(f"\\x{code:02x}" if code < 0x100 else f"\\u{code:04x}")
    return "".join(out)
