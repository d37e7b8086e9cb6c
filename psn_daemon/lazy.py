"""Package exports imported on first use (PEP 562), so that importing a package for its light
modules (command-line options for ``--help``) does not pull in numpy or scipy."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy_exports(package: str, namespace: dict[str, Any], home: dict[str, str]
                 ) -> Callable[[str], Any]:
    """A module ``__getattr__`` for ``package``: each name in ``home`` is imported from the
    module it maps to on first use and then kept in ``namespace`` (the package's globals)."""

    def getattr_(name: str) -> Any:
        mod = home.get(name)
        if mod is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(mod), name)
        namespace[name] = value  # later look-ups skip this function
        return value

    return getattr_
