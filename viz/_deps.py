"""Optional dependencies of the `viz` extra, imported only when a feature asks for them."""

from __future__ import annotations

import importlib
from types import ModuleType

EXTRA_HINT = "pip install 'drc[viz]'"


def require(module: str, feature: str) -> ModuleType:
    """Import `module` for `feature` (e.g. "MP4 output"); ImportError naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{feature} needs the Python package `{module.split('.')[0]}`: {EXTRA_HINT} ({err})"
        ) from err
