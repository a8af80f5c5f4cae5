"""Sphinx configuration of the sb3-semdice documentation."""

from __future__ import annotations

import importlib
import inspect
import os
import re
import runpy
import sys
from pathlib import Path
from typing import Any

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
    # MathJax itself, copied into the site: the formulas render without network access.
    "sphinx-mathjax-offline",
    "sphinx.ext.viewcode",
]

exclude_patterns = ["_build"]

# The docstrings are in Stable-Baselines3's reST style (":param x:"), which autodoc reads as it is.
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": True}

# Every reference must resolve. Those into Python's, numpy's, torch's, gymnasium's, SB3's and the other libraries'
# documentation would need those projects' inventories, which a build without network access cannot fetch: they stay
# plain text. So do the names that the libraries' own type hints and docstrings bring in (the ``env`` attribute of
# gymnasium's wrappers, SB3's type aliases, the type variables of ``load``).
nitpicky = True
_THIRD_PARTY = r"(builtins|collections|io|os|pathlib|argparse|types|typing|numpy|np|torch|th|nn|gymnasium|gym|spaces"
_THIRD_PARTY += r"|stable_baselines3|rl_zoo3|optuna|tqdm)"
nitpick_ignore_regex = [
    (r"py:.*", _THIRD_PARTY + r"\..*"),
    (r"py:.*", r"(SAC|TD3|DDPG|VecEnv|GymEnv|Schedule|MaybeCallback|ActionNoise|ReplayBuffer|BaseFeaturesExtractor)"),
    (r"py:.*", r"(Env|WrapperActType|WrapperObsType|SACPolicy|Module|tqdm|Self[A-Za-z]*)"),
    (r"py:attr", r"env"),
    # This package's type variables.
    (r"py:class", r"(sb3_semdice\..*\.)?Returns"),
]

html_theme = "furo"
html_title = f"sb3-semdice {release}"
html_static_path = ["_static"]
html_css_files = ["custom.css"]

_PACKAGE = "sb3_semdice"


def _import(name: str) -> Any:
    """:return: the object a dotted name of this package names (its longest importable module, then attributes)"""
    parts = name.split(".")
    for split in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:split]))
        except ImportError:
            continue
        try:
            for attribute in parts[split:]:
                obj = getattr(obj, attribute)
        except AttributeError:
            return None
        return obj
    return None


def _is_api_object(obj: Any) -> bool:
    # Classes and functions only: their identity names one object, where ints and strings are shared.
    return inspect.isclass(obj) or inspect.isroutine(obj)


def _documented_names(env: Any) -> dict[int, str]:
    """:return: the documented full name of each class and function of this package that an API page documents"""
    names: dict[int, str] = {}
    for name, *_ in env.get_domain("py").get_objects():
        if name.startswith(_PACKAGE + "."):
            obj = _import(name)
            if _is_api_object(obj):
                names.setdefault(id(obj), name)
    return names


def _link_by_identity(app: Any, env: Any, node: Any, contnode: Any) -> Any:
    """
    Link a reference to an object of this package that an API page documents under another name: the modules
    re-export their classes and functions (``sb3_semdice.finetune.load_pretrained`` is
    ``sb3_semdice.finetune.pretrained.load_pretrained``), and docstrings and type hints name them where they are
    defined.
    """
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"].lstrip("~.")
    module = node.get("py:module") or ""
    candidates = [target, f"{module}.{target}"] if module else [target]
    if node.get("py:class"):
        candidates.insert(0, f"{module}.{node['py:class']}.{target}")
    if not hasattr(env, "_semdice_documented_names"):
        env._semdice_documented_names = _documented_names(env)
    domain = env.get_domain("py")
    for candidate in candidates:
        if not candidate.startswith(_PACKAGE + "."):
            continue
        obj = _import(candidate)
        documented = env._semdice_documented_names.get(id(obj)) if _is_api_object(obj) else None
        if documented is not None:
            return domain.resolve_xref(env, node["refdoc"], app.builder, "obj", documented, node, contnode)
    # A bare name in a docstring of an object documented under its re-exported name (``SEMDICEPolicy`` in
    # ``sb3_semdice.SEMDICE``'s): the one object of this package that an API page documents under that name.
    if "." not in target:
        named = {name for name, *_ in domain.get_objects() if name.startswith(_PACKAGE + ".")}
        matches = [name for name in named if name.endswith("." + target)]
        if len(matches) == 1:
            return domain.resolve_xref(env, node["refdoc"], app.builder, "obj", matches[0], node, contnode)
    return None


def _documented_modules_and_classes() -> tuple[set[str], set[int]]:
    """:return: the modules the API pages document with ``automodule``, and the classes they name in ``autoclass``"""
    modules: set[str] = set()
    classes: set[int] = set()
    for page in (ROOT / "docs" / "modules").glob("*.rst"):
        for kind, name in re.findall(r"^\s*\.\. auto(module|class):: (\S+)", page.read_text(), flags=re.MULTILINE):
            if kind == "module":
                modules.add(name)
            else:
                classes.add(id(_import(name)))
    return modules, classes


_DOCUMENTED = _documented_modules_and_classes()


def _public_bases(bases: list[type]) -> list[type]:
    """
    :return: ``bases`` with each base of this package that no API page documents (a private mixin, a class that
        only shares code inside the package) replaced by its own bases, so that the page shows what a reader can look
        up: ``OffPolicyAlgorithm``, ``ReplayBuffer``, ``SAC``
    """
    modules, classes = _DOCUMENTED
    public: list[type] = []
    for base in bases:
        internal = base.__module__.startswith(_PACKAGE) and (
            base.__name__.startswith("_") or (base.__module__ not in modules and id(base) not in classes)
        )
        for shown in _public_bases(list(base.__bases__)) if internal else [base]:
            if shown is not object and shown not in public:
                public.append(shown)
    return public


def _show_public_bases(app: Any, name: str, obj: Any, options: Any, bases: list[type]) -> None:
    bases[:] = _public_bases(bases)


def setup(app: Any) -> None:
    app.connect("missing-reference", _link_by_identity)
    app.connect("autodoc-process-bases", _show_public_bases)
