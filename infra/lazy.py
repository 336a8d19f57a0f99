"""Modules imported on their first use, so that light commands stay light (issue 17)."""

from __future__ import annotations

import importlib


class LazyModule:
    """Stands for the module ``name`` and imports it on the first attribute asked for: trimesh
    costs about a second of imports and pyproj a tenth, and ``sinroute info`` of a file sinroute
    wrote needs neither."""

    def __init__(self, name: str):
        self._name = name

    def __getattr__(self, attr):
        return getattr(importlib.import_module(self._name), attr)
