"""Package attributes imported on first use (PEP 562), so that importing one submodule of a package does not load
the package's heavier siblings (the EKF's scipy.linalg and scipy.stats, the back-end solvers' scipy.sparse):
`vslam run` loads them only if the run uses them. A lazy name must not also be the name of one of the package's
submodules (importing that submodule would bind the module to the name).

    # in a package's __init__.py
    __getattr__, __dir__ = lazy_exports(__name__, {"vslam.filter.ekf_slam": ("EkfSlam", "FrameUpdate"), ...})
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping


def lazy_exports(
    package: str, modules: Mapping[str, tuple[str, ...]]
) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """The module-level `__getattr__` and `__dir__` of package `package` whose public names (the values of
    `modules`) are loaded from their modules (the keys) on first access, then kept in the package's namespace."""
    namespace = sys.modules[package].__dict__
    exports = {name: module for module, names in modules.items() for name in names}

    def __getattr__(name: str) -> object:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value  # later accesses are ordinary attribute lookups
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exports))

    return __getattr__, __dir__
