"""Figures of the benchmarks and studies, drawn to files only."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import Any

from sb3_semdice.common.files import atomic_path


def pyplot() -> ModuleType:
    """:return: matplotlib's pyplot on the file-only Agg backend, imported only when a figure is drawn"""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(figure: Any, path: Path, dpi: int) -> None:
    """
    Write a figure to ``path`` through :func:`~sb3_semdice.common.files.atomic_path` (never half an image), and
    close it.

    :param figure: A matplotlib figure.
    :param path: The image file; its suffix names the format (matplotlib reads it from the temporary file's).
    :param dpi: Its resolution.
    """
    with atomic_path(path, suffix=path.suffix) as temporary:
        figure.savefig(temporary, dpi=dpi)
    pyplot().close(figure)
