"""Writing files so that a failed write never destroys what was there before."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from collections.abc import Callable, Iterable, Iterator
from functools import partial
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[Path]:
    """
    A temporary path beside ``path`` to write to; when the block ends without an error it replaces ``path`` in one
    rename, and when it raises (a full disk, a file-size limit, an interruption) it is removed and ``path`` is left
    exactly as it was.

    :param path: The file to write.
    :param suffix: The temporary file's suffix, for writers that add one when it is missing (SB3's ``save`` adds
        ``.zip``).
    :return: The temporary path (a context manager's value).
    """
    target = Path(path)
    prefix = f".{target.name}."
    with _errors_name(target, prefix):
        target.parent.mkdir(parents=True, exist_ok=True)
        descriptor, name = tempfile.mkstemp(dir=target.parent, prefix=prefix, suffix=suffix or ".partial")
        os.close(descriptor)
        temporary = Path(name)
        try:
            yield temporary
            # mkstemp makes the file private; the written file gets the permissions an ordinary open would give it.
            os.chmod(temporary, 0o666 & ~_umask())
            os.replace(temporary, target)
        finally:
            with contextlib.suppress(FileNotFoundError):
                temporary.unlink()


@contextlib.contextmanager
def _errors_name(target: Path, prefix: str) -> Iterator[None]:
    """
    Inside the block, an ``OSError`` about a temporary file beside ``target`` (its name starts with ``prefix``), or
    about no file (a full disk), is raised as the same error about ``target``: the file the caller asked for, not a
    name it never gave.
    """
    try:
        yield
    except OSError as error:
        filename = error.filename
        about_temporary = isinstance(filename, (str, bytes)) and Path(os.fsdecode(filename)).name.startswith(prefix)
        if error.errno is None or not (filename is None or about_temporary):
            raise
        # OSError(errno, ...) is the errno's own subclass (PermissionError, ...), as the error was.
        raise OSError(error.errno, error.strerror, os.fspath(target)) from error


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """
    Write ``text`` to ``path`` through :func:`atomic_path`.

    :param path: The file to write.
    :param text: Its new content.
    """
    with atomic_path(path) as temporary:
        temporary.write_text(text)


def save_atomically(write: Callable[[Any], None], path: str | os.PathLike[str] | io.IOBase, suffix: str) -> None:
    """
    ``write(path)`` through :func:`atomic_path`, for SB3's writers: the temporary file replaces the file that SB3
    would write (``suffix`` added to a path that has none, ``_2`` appended to a folder's name, with SB3's warning)
    only once it is whole. A file object is written to as it is.

    :param write: SB3's writer (``model.save``, ``model.save_replay_buffer``), given the temporary path.
    :param path: Where the caller asked to write.
    :param suffix: The suffix SB3's writer adds to a path that has none (``"zip"``, ``"pkl"``).
    """
    if isinstance(path, io.IOBase):
        write(path)
        return
    target = Path(path)
    if target.suffix == "":
        target = Path(f"{target}.{suffix}")
    if target.is_dir():
        warnings.warn(f"Path '{target}' is a folder. Will save instead to {target}_2", stacklevel=3)
        target = Path(f"{target}_2")
    with atomic_path(target, suffix=f".{suffix}") as temporary:
        write(temporary)


class AtomicSave:
    """
    A mixin for SB3 algorithms whose ``save`` goes through :func:`save_atomically`: a failed save (a full disk, a
    file-size limit) leaves the model that was saved there before as it was. Put it before the algorithm's class.
    """

    def save(
        self,
        path: str | os.PathLike[str] | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``: a path without a suffix gets ``.zip``; a failed write leaves the file as it was.

        :param path: The zip to write, or a file object.
        :param exclude: Attributes not to save (SB3's ``exclude``).
        :param include: Attributes to save that would be excluded (SB3's ``include``).
        """
        save_atomically(partial(super().save, exclude=exclude, include=include), path, suffix="zip")  # type: ignore[misc]
