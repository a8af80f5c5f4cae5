"""The scripts under ``scripts/``, imported as modules for the tests."""

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_script(name: str) -> ModuleType:
    """
    :param name: the script's file name without ``.py``, e.g. ``"finetune_study"``
    :return: the script, imported; its folder is on ``sys.path`` while it imports, as scripts import their neighbours
    """
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(SCRIPTS))
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(SCRIPTS))
    return module
