"""One entry point for every city source: ``sinroute city --from FILE [--from FILE ...]``."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path

from .city import City, load_city
from infra.errors import InputError
from .geo import Window
from .insite import INSITE_GEOMETRY_SUFFIXES, city_from_insite
from .materials import DEFAULT_MATERIAL, get_material
from .osm import DEFAULT_HEIGHT_M, city_from_osm
from .sionna import SIONNA_PREFIX, city_from_sionna_xml, sionna_scene_path

MESH_SUFFIXES = (".glb", ".gltf", ".ply", ".obj", ".stl", ".off", ".dae")


@dataclass(frozen=True)
class SourceOptions:
    """Options of ``sinroute city --from``; each source uses the ones that apply to it."""

    window: Window | None = None
    default_height_m: float = DEFAULT_HEIGHT_M
    height_property: str = "height"
    crs: str | None = None
    origin: tuple[float, float] | None = None
    material: str = DEFAULT_MATERIAL


def source_kind(source: str) -> str:
    """The kind of a city source, by its prefix or suffix: sionna, osm, geojson, insite, mesh."""
    name = source.lower()
    if name.startswith(SIONNA_PREFIX):
        return "sionna"
    if name.endswith((".osm", ".osm.gz", ".osm.bz2", ".pbf")):
        return "osm"
    if name.endswith((".geojson", ".json")):
        return "geojson"
    if name.endswith(".xml"):
        return "sionna"
    if name.endswith(INSITE_GEOMETRY_SUFFIXES):
        return "insite"
    if name.endswith(MESH_SUFFIXES):
        return "mesh"
    raise InputError(
        "unknown city source; allowed: .osm/.osm.gz/.osm.pbf, .geojson, Mitsuba .xml or sionna:NAME, "
        f"InSite .city/.ter, meshes ({', '.join(MESH_SUFFIXES)})",
        source=source,
    )


def city_from_sources(sources: list[str], options: SourceOptions | None = None) -> City:
    """Load a City from one source, or from several InSite .city/.ter files together; a source
    read before comes from the cache (:mod:`maps.citycache`)."""
    options = options or SourceOptions()
    get_material(options.material, source="--default-material")
    if not sources:
        raise InputError("give at least one --from FILE")
    kinds = {source_kind(s) for s in sources}
    if len(sources) > 1 and kinds != {"insite"}:
        raise InputError("several --from files can only be InSite .city/.ter files of one project",
                         source=",".join(sources))
    kind, source = kinds.pop(), sources[0]
    if kind == "mesh":
        return load_city(source, default_material=options.material)  # already one quick read
    from .citycache import cached_city

    city, _ = cached_city(_input_files(kind, sources), {"kind": kind, "sources": list(sources), **asdict(options)},
                          lambda: _read(kind, sources, options))
    return city


def _input_files(kind: str, sources: list[str]) -> list[Path]:
    """Every file a source reads: the file itself, and for a Mitsuba scene the meshes its XML names."""
    if kind != "sionna":
        return [Path(s) for s in sources]
    label = sources[0]
    xml = sionna_scene_path(label[len(SIONNA_PREFIX):]) if label.startswith(SIONNA_PREFIX) else Path(label)
    try:
        text = xml.read_text(errors="replace")
    except OSError:
        return [xml]
    named = re.findall(r'name\s*=\s*"filename"\s+value\s*=\s*"([^"]+)"', text)
    return [xml] + sorted({xml.parent / name for name in named})


def _read(kind: str, sources: list[str], options: SourceOptions) -> City:
    from .geojson import city_from_geojson

    source = sources[0]
    if kind == "insite":
        return city_from_insite(sources)
    if kind == "sionna":
        return city_from_sionna_xml(source)
    if kind == "osm":
        return city_from_osm(source, window=options.window, default_height_m=options.default_height_m,
                             material=options.material, origin=options.origin)
    return city_from_geojson(source, height_property=options.height_property,
                             default_height_m=options.default_height_m, crs=options.crs,
                             window=options.window, material=options.material, origin=options.origin)
