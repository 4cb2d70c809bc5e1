"""Lazy public names for the stage packages (PEP 562 module ``__getattr__``).

Each stage package (``pipeline.frontend``, ``pipeline.cylinder``, ...) names its entry points
in its ``__init__``, but importing them all eagerly would make ``import pipeline.stalks.slices``
pay for SciPy's optimiser through the tracking module, and a command line that must start at
once could not import any parameter model. A name is imported from its module the first time
it is asked for, and then kept on the package like any other attribute.
"""

from collections.abc import Callable
from importlib import import_module
from typing import Any


def lazy_exports(
    package: str, modules: dict[str, list[str]]
) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for ``package`` exporting, from each of its
    submodules (keys, relative names), the listed public names."""
    where = {name: f"{package}.{module}" for module, names in modules.items() for name in names}
    public = sorted(where)

    def __getattr__(name: str) -> Any:  # noqa: N807 (the module hook's required name)
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(import_module(where[name]), name)
        setattr(import_module(package), name, value)
        return value

    def __dir__() -> list[str]:  # noqa: N807
        return public

    return __getattr__, __dir__, public
