"""Geometry: cities as triangle meshes with a material per face. Knows nothing of radio.

The names below are imported on first use, so that ``import infra.errors`` (which every layer
does) does not load trimesh.
"""

from importlib import import_module

_EXPORTS = {
    "City": "city", "city_from_parts": "city", "load_city": "city",
    "procedural_city": "procedural", "PRESETS": "procedural",
    "MATERIALS": "materials", "Material": "materials", "get_material": "materials",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
