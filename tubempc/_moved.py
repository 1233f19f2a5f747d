"""Names that moved keep working for a release, with a warning: one module ``__getattr__``
for every module that had them."""

from __future__ import annotations

import importlib
import warnings

__all__ = ["moved_names"]


def moved_names(module: str, moved: dict[str, str | tuple[str, str]]):
    """A module ``__getattr__`` (``__getattr__ = moved_names(__name__, {...})``) that gives
    each old name of ``moved`` — ``{name: "new.module"}`` (the same name there) or ``{name:
    ("new.module", "new_name")}`` — with a ``DeprecationWarning``, importing its new module
    only then, and refuses any other name as a module does."""

    def __getattr__(name: str):
        where = moved.get(name)
        if where is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        target, attr = where if isinstance(where, tuple) else (where, name)
        warnings.warn(f"{module}.{name} moved to {target}.{attr}", DeprecationWarning,
                      stacklevel=2)  # fmt: skip
        return getattr(importlib.import_module(target), attr)

    return __getattr__
