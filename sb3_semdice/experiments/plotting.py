"""Figures of the benchmarks and studies, drawn to files only."""

from __future__ import annotations

from types import ModuleType


def pyplot() -> ModuleType:
    """:return: matplotlib's pyplot on the file-only Agg backend, imported only when a figure is drawn"""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
