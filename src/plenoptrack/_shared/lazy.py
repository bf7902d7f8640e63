"""Package faces that import their modules on first use.

A command-line process pays for every module it imports; a face such as
:mod:`plenoptrack.locate` or :mod:`plenoptrack.track` names its public objects without
importing numpy, pandas or numba until one of them is used. Each face lists where its
names live and installs :func:`lazy_exports`' two functions as its module-level
``__getattr__`` and ``__dir__`` (PEP 562).
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, home: dict[str, str], names: Iterable[str]
                 ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``(__getattr__, __dir__)`` for the face of ``package``.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    home : dict
        Public name -> the submodule (relative to ``package``) that defines it.
    names : iterable of str
        The package's ``__all__``.

    Returns
    -------
    (callable, callable)
        ``__getattr__(name)`` imports ``package.home[name]`` and caches the value in the
        package's namespace; ``__dir__()`` lists the namespace and ``names``.

    Examples
    --------
    >>> from plenoptrack._shared.lazy import lazy_exports
    >>> getattr_, dir_ = lazy_exports("plenoptrack.track", {"link": "linker"}, ["link"])
    >>> getattr_("link").__name__
    'link'
    """
    exported = tuple(names)

    def __getattr__(name: str) -> Any:
        where = home.get(name)
        if where is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{where}"), name)
        vars(sys.modules[package])[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *exported})

    return __getattr__, __dir__
