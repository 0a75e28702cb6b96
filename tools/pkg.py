"""Load the repository as the package ``elastic_mesh_capture`` without installing it.

The repository root is the extension's package (it has ``__init__.py`` and uses relative
imports), so scripts and tests import it under the extension's id.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAME = "elastic_mesh_capture"


def load_package(name: str = NAME):
    """Import the repository root as package ``name`` (idempotent) and return it."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(
        name, ROOT / "__init__.py", submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
