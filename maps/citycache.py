"""The cache of cities read from slow sources (Sionna scenes, OSM extracts, GeoJSON, InSite projects).

Reading munich's PLY files or an OSM extract takes seconds; the same city from sinroute's own
PLY takes a fraction of that. :func:`cached_city` keeps every city it builds as a PLY in the
``cities`` folder of sinroute's cache (:mod:`infra.cache`), under a key made of everything the
city depends on:

- the bytes of every input file (for a Mitsuba scene, every file of its folder: the XML and the
  meshes it names), read in full and hashed (SHA-256), so an edited file is a new key;
- the options of the read (window, heights, CRS, origin, material);
- the source code of the readers (every module of :mod:`maps`) and the versions of the libraries
  they build with (numpy, trimesh, shapely, pyproj, osmium, mapbox-earcut), so a new version of
  sinroute or of a library never reads a city an older one built.

:func:`content_key` keys what is computed from a city's content alone (the tracer's planar
faces and edges, kept by :func:`infra.cache.cached_arrays`).
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from infra.cache import (CACHE_FORMAT, MAX_HASHED_BYTES, cache_root, hash_file, library_version, prune,
                         read_entry, write_entry)

#: The most the ``cities`` folder holds [bytes]; past it, the cities read longest ago are deleted
#: (and read again from their sources when needed).
MAX_CITIES_BYTES = 5_000_000_000


def cache_dir() -> Path | None:
    """The cities' cache folder, or None when ``SINROUTE_NO_CACHE`` is set."""
    root = cache_root()
    return None if root is None else root / "cities"


#: Libraries whose versions a city may depend on (mesh building, footprints, projections, OSM).
LIBRARIES = ("numpy", "trimesh", "shapely", "pyproj", "osmium", "mapbox-earcut")


@functools.cache
def _code_digest(extra: tuple[Path, ...] = (), libraries: tuple[str, ...] = ()) -> str:
    """The readers' source code and the versions of the libraries they build cities with (and
    the source files ``extra`` and versions of ``libraries`` besides: hashed after the readers'
    digest, which is computed once a process)."""
    digest = hashlib.sha256()
    if extra or libraries:
        digest.update(_code_digest().encode())
        modules, names = list(extra), libraries
    else:
        modules, names = sorted(Path(__file__).parent.glob("*.py")), LIBRARIES
    for module in modules:
        hash_file(digest, module)
    for library in names:
        digest.update(f"{library}={library_version(library)}".encode())
    return digest.hexdigest()


def city_key(files: list[Path], options: dict) -> str:
    """The cache key of a city read from ``files`` (a folder is hashed file by file) with ``options``."""
    digest = hashlib.sha256()
    digest.update(json.dumps({"format": CACHE_FORMAT, "code": _code_digest(), "options": options},
                             sort_keys=True, default=repr).encode())
    total = 0
    for item in files:
        members = sorted(p for p in item.rglob("*") if p.is_file()) if item.is_dir() else [item]
        digest.update(f"<{len(members)}>".encode())
        for path in members:
            total += path.stat().st_size
            if total > MAX_HASHED_BYTES:
                raise _TooLarge()
            digest.update(str(path.relative_to(item) if item.is_dir() else path.name).encode())
            hash_file(digest, path)
    return digest.hexdigest()


class _TooLarge(Exception):
    """Inputs too large to hash for a key: read without the cache."""


def cached_city(files: list[Path], options: dict, build: Callable):
    """The city ``build()`` makes from ``files`` with ``options``, from the cache when it holds it.

    Returns (city, whether it came from the cache). Errors of ``build`` pass through untouched
    (a bad input is never cached).
    """
    from .city import load_city

    folder = cache_dir()
    if folder is None or not all(f.exists() for f in files):
        return build(), False
    try:
        key = city_key(files, options)
    except (OSError, _TooLarge):
        return build(), False
    entry = folder / f"{key}.ply"
    city = read_entry(entry, lambda: load_city(entry))
    if city is not None:
        return city, True
    city = build()
    if write_entry(entry, lambda tmp: tmp.write_bytes(city._ply_bytes())):
        prune(folder, MAX_CITIES_BYTES)
    return city, False


def content_key(city, what: str, code: tuple[Path, ...] = (), libraries: tuple[str, ...] = (),
                options: dict | None = None) -> str:
    """The cache key of ``what`` computed from ``city``'s content alone: its mesh (vertices and
    triangles), the faces' materials and buildings, the source files ``code`` that compute it
    (with :mod:`maps`' own and its libraries', and ``libraries``' versions) and ``options``."""
    import numpy as np

    digest = hashlib.sha256()
    digest.update(json.dumps({"format": CACHE_FORMAT, "what": what, "options": options or {},
                              "code": _code_digest(tuple(code), tuple(libraries))},
                             sort_keys=True, default=repr).encode())
    for array in (city.mesh.vertices, city.mesh.faces, city.face_material, city.face_building):
        array = np.ascontiguousarray(array)
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


