"""
How the command lines (``python -m sb3_semdice.finetune``, ``semdice-zoo``) end on an error: a user's mistake in one
line, anything else with its traceback.

A mistake is what a check of the user's input found: an error with a message, raised by a ``raise`` or ``assert``
statement of sb3-semdice's own code (its checks of arguments, flags, files and faults) or of the scripts a command
runs (rl_zoo3 checks its arguments with ``assert``). The same kind of error coming from anywhere else, such as a call
that failed inside torch, SB3 or our own code, is a bug, and keeps its traceback.
"""

from __future__ import annotations

import dis
import importlib.util
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType

PACKAGE_FOLDER = Path(__file__).resolve().parents[1]
# What the checks raise; any other error (KeyError, RuntimeError, ...) is a bug wherever it is raised.
CHECK_ERRORS = (ValueError, TypeError, AssertionError, FileNotFoundError, FloatingPointError)


def module_file(name: str) -> Path:
    """
    :param name: a module's import name
    :return: its source file, found without importing it (``rl_zoo3.record_video`` is a script that runs on import)
    """
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(f"No module named {name!r}.")
    return Path(spec.origin).resolve()


def _innermost(traceback: TracebackType) -> TracebackType:
    while traceback.tb_next is not None:
        traceback = traceback.tb_next
    return traceback


def _raised_by_a_statement(traceback: TracebackType) -> bool:
    """:return: whether the frame of ``traceback`` raised by a ``raise`` or ``assert`` statement, not a failed call"""
    code = traceback.tb_frame.f_code
    return any(
        instruction.offset == traceback.tb_lasti and instruction.opname == "RAISE_VARARGS"
        for instruction in dis.get_instructions(code)
    )


def raised_by_a_check(error: BaseException, checking_files: Sequence[Path] = ()) -> bool:
    """
    :param error: the exception that ended a command
    :param checking_files: scripts whose ``raise`` and ``assert`` statements check the user's input too
    :return: whether ``error`` is a user's mistake: one of :data:`CHECK_ERRORS`, with a message, raised by a
        ``raise`` or ``assert`` statement of sb3-semdice or of one of ``checking_files``
    """
    if not isinstance(error, CHECK_ERRORS) or not str(error).strip() or error.__traceback__ is None:
        return False
    innermost = _innermost(error.__traceback__)
    path = Path(innermost.tb_frame.f_code.co_filename).resolve()
    in_checking_code = path.is_relative_to(PACKAGE_FOLDER) or path in checking_files
    return in_checking_code and _raised_by_a_statement(innermost)


@contextmanager
def one_line_mistakes(prefix: str, checking_files: Sequence[Path] = ()) -> Iterator[None]:
    """
    End the program on a user's mistake (:func:`raised_by_a_check`) with one line, ``<prefix>error: <message>``,
    and exit status 1; let any other error through with its traceback.

    :param prefix: what the line starts with, e.g. the program's name and ``": "``
    :param checking_files: scripts whose ``raise`` and ``assert`` statements check the user's input too
    """
    try:
        yield
    except CHECK_ERRORS as error:
        if not raised_by_a_check(error, checking_files):
            raise
        # SystemExit prints its message to stderr and exits with status 1.
        raise SystemExit(f"{prefix}error: {' '.join(str(error).split())}") from None
