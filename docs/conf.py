"""Sphinx configuration of the sb3-semdice documentation."""

import os
import runpy
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# autodoc imports the package from this checkout; dm-control, which the environments import, needs no renderer here.
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "disable")

project = "sb3-semdice"
author = "sb3-semdice contributors"
copyright = "sb3-semdice contributors"
release = version = runpy.run_path(str(ROOT / "sb3_semdice" / "version.py"))["__version__"]

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

exclude_patterns = ["_build"]

# The docstrings are in Stable-Baselines3's reST style (":param x:"), which autodoc reads as it is.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}
# References to torch, gymnasium and SB3 objects cannot resolve without those projects' inventories, which a build
# without network access cannot fetch: leave them as plain text instead of warning about each.
nitpicky = False

html_theme = "furo"
html_title = f"sb3-semdice {release}"
