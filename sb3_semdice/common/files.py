"""Writing files so that a failed write never destroys what was there before."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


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
    target.parent.mkdir(parents=True, exist_ok=True)
    descriptor, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=suffix or ".partial")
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


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """
    Write ``text`` to ``path`` through :func:`atomic_path`.

    :param path: The file to write.
    :param text: Its new content.
    """
    with atomic_path(path) as temporary:
        temporary.write_text(text)
