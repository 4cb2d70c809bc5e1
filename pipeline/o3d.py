"""Open3D without its visualisation: every module of the library gets Open3D from here.

``import open3d`` runs ``import open3d.visualization``, which imports dash, plotly and werkzeug
for its web viewer: about a third of a command's start-up, for nothing the library uses
(geometry, k-d trees, registration, ray casting). :func:`open3d` first puts a stand-in module
under that name, so Open3D's own ``import open3d.visualization`` finds it and moves on; the
stand-in imports the real visualisation the first time anything asks it for a name, so code that
does want Open3D's viewer still gets it.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import sys
import types
from typing import Any

_VISUALIZATION = "open3d.visualization"


class _DeferredVisualization(types.ModuleType):
    """Stands in for ``open3d.visualization`` until one of its names is used."""

    def __getattr__(self, name: str) -> Any:
        spec = self.__spec__
        assert spec is not None and spec.loader is not None
        real = importlib.util.module_from_spec(spec)
        sys.modules[_VISUALIZATION] = real
        try:
            spec.loader.exec_module(real)
        except BaseException:
            sys.modules[_VISUALIZATION] = self
            raise
        parent = sys.modules["open3d"]
        parent.visualization = real  # type: ignore[attr-defined]
        return getattr(real, name)


def open3d() -> types.ModuleType:
    """The ``open3d`` module, imported (once) without its visualisation."""
    if "open3d" in sys.modules:
        return sys.modules["open3d"]
    package = importlib.util.find_spec("open3d")
    locations = None if package is None else package.submodule_search_locations
    spec = importlib.machinery.PathFinder.find_spec(_VISUALIZATION, locations)
    if spec is None:
        import open3d as o3d

        return o3d
    stand_in = _DeferredVisualization(_VISUALIZATION)
    stand_in.__spec__ = spec
    stand_in.__path__ = list(spec.submodule_search_locations or [])
    sys.modules[_VISUALIZATION] = stand_in
    import open3d as o3d

    # The import system binds a submodule to its package only when it loads it itself.
    o3d.visualization = stand_in  # type: ignore[attr-defined]
    return o3d
