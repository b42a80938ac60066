"""Lazy package attributes (PEP 562): a package names its exports without importing them.

``import needleplan`` then costs almost nothing (no numpy, scipy or matplotlib), and each name
imports its module on first use; the CLI starts fast and so do worker processes.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from typing import Any


def lazy_exports(
    package: str, exports: dict[str, str], submodules: Iterable[str] = ()
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """Module ``__getattr__`` and ``__dir__`` for ``package``.

    Parameters
    ----------
    package : the package's ``__name__``
    exports : public name -> module (relative to ``package`` when it starts with ``.``)
    submodules : subpackages or modules reachable as attributes (``needleplan.fem``)
    """
    subs = frozenset(submodules)

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is not None:
            value = getattr(importlib.import_module(module, package), name)
        elif name in subs:
            value = importlib.import_module(f"{package}.{name}")
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        import sys

        setattr(sys.modules[package], name, value)  # later lookups skip __getattr__
        return value

    def __dir__() -> list[str]:
        import sys

        return sorted(set(vars(sys.modules[package])) | set(exports) | subs)

    return __getattr__, __dir__
