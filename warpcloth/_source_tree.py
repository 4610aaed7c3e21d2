"""Makes a source checkout import as the installed package does.

The wheel maps the repository's top-level ``kernels/``, ``shaders/`` and ``scenes/`` folders to the subpackages
``warpcloth.kernels``, ``warpcloth.shaders`` and ``warpcloth.scenes`` (pyproject.toml's ``package-dir``). Imported
from a checkout (``python -m pytest``, a script or a notebook started in the repository root), ``warpcloth/`` has
no such subfolders; the folders beside it are registered under those names instead, so that both work the same.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

TOP_LEVEL_PACKAGES = ("kernels", "shaders", "scenes")


def mount_top_level_packages() -> None:
    """Registers ``warpcloth.<name>`` for each top-level folder that is not already a subpackage of ``warpcloth``."""
    package = Path(__file__).resolve().parent
    for name in TOP_LEVEL_PACKAGES:
        full_name = f"warpcloth.{name}"
        if full_name in sys.modules or (package / name / "__init__.py").is_file():
            continue  # installed, or an editable install's finder already maps it
        if importlib.util.find_spec(full_name) is not None:
            continue
        init = package.parent / name / "__init__.py"
        if not init.is_file():
            continue
        spec = importlib.util.spec_from_file_location(full_name, init, submodule_search_locations=[str(init.parent)])
        module = importlib.util.module_from_spec(spec)
        sys.modules[full_name] = module
        spec.loader.exec_module(module)
        setattr(sys.modules["warpcloth"], name, module)
