"""Geometry: cities as triangle meshes with a material per face. Knows nothing of radio."""

from .city import City, city_from_parts, load_city
from .errors import InputError, NotSupportedError, SinrouteError
from .materials import MATERIALS, Material, get_material
from .procedural import PRESETS, procedural_city

__all__ = [
    "City",
    "city_from_parts",
    "load_city",
    "procedural_city",
    "PRESETS",
    "MATERIALS",
    "Material",
    "get_material",
    "InputError",
    "NotSupportedError",
    "SinrouteError",
]
