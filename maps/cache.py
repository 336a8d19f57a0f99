"""A cache of cities read from slow sources (Sionna scenes, OSM extracts, GeoJSON, InSite projects).

Reading munich's PLY files or an OSM extract takes seconds; the same city from sinroute's own
PLY takes a fraction of that. :func:`cached_city` keeps every city it builds as a PLY in
the user's cache folder, under a key made of everything the city depends on:

- the bytes of every input file (for a Mitsuba scene, every file of its folder: the XML and the
  meshes it names), read in full and hashed (SHA-256), so an edited file is a new key;
- the options of the read (window, heights, CRS, origin, material);
- the source code of the readers (every module of :mod:`maps`) and the versions of the libraries
  they build with (numpy, trimesh, shapely, pyproj, osmium, mapbox-earcut), so a new version of
  sinroute or of a library never reads a city an older one built.

A key therefore never goes stale; an entry that cannot be read (cut, edited) is deleted and the
city rebuilt. The folder is ``$SINROUTE_CACHE_DIR``, else ``$XDG_CACHE_HOME/sinroute``, else
``~/.cache/sinroute``; its ``cities`` and ``traced`` folders are safe to delete at any time.

:func:`cached_arrays` keeps what is computed from a city's content alone in the same way, as
numpy arrays (``.npz``, read without pickle) in another folder beside ``cities``: the tracer's
planar faces and edges (``traced``, :mod:`raytrace.tracer`), which cost a first trace of a
large scene in a new process more than its Embree scene does; keyed by :func:`content_key`.
``SINROUTE_NO_CACHE=1`` turns the cache off. Writing is atomic, and a cache that cannot be
written (a read-only home) is skipped: it only ever saves time.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

from .errors import InputError

#: Bump to drop every entry when the cached file's meaning changes.
CACHE_FORMAT = 1
#: Inputs larger than this together are read without the cache (hashing them would cost seconds).
MAX_HASHED_BYTES = 1_000_000_000


def cache_root() -> Path | None:
    """sinroute's cache folder, or None when ``SINROUTE_NO_CACHE`` is set."""
    if os.environ.get("SINROUTE_NO_CACHE", "").strip() not in ("", "0"):
        return None
    root = os.environ.get("SINROUTE_CACHE_DIR")
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        root = os.path.join(base, "sinroute")
    return Path(root)


def cache_dir() -> Path | None:
    """The cities' cache folder, or None when ``SINROUTE_NO_CACHE`` is set."""
    root = cache_root()
    return None if root is None else root / "cities"


def _hash_file(digest, path: Path) -> None:
    digest.update(str(path.name).encode() + b"\0")
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)


#: Libraries whose versions a city may depend on (mesh building, footprints, projections, OSM).
LIBRARIES = ("numpy", "trimesh", "shapely", "pyproj", "osmium", "mapbox-earcut")


@functools.cache
def _version(library: str) -> str:
    """The installed version of ``library``, or "none"."""
    from importlib import metadata

    try:
        return metadata.version(library)
    except metadata.PackageNotFoundError:
        return "none"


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
        _hash_file(digest, module)
    for library in names:
        digest.update(f"{library}={_version(library)}".encode())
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
            _hash_file(digest, path)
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
    city = _read_entry(entry, lambda: load_city(entry))
    if city is not None:
        return city, True
    city = build()
    if _write_entry(entry, lambda tmp: tmp.write_bytes(city._ply_bytes())):
        _prune(folder, MAX_CITIES_BYTES)
    return city, False


#: The most the ``cities`` folder and each folder of :func:`cached_arrays` (``traced``) hold
#: [bytes]; past it, the entries read longest ago are deleted (a city is read again from its
#: source, arrays are computed again).
MAX_CITIES_BYTES = 5_000_000_000
MAX_ARRAYS_BYTES = 2_000_000_000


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


def cached_arrays(folder_name: str, key: Callable[[], str], names: tuple[str, ...], build: Callable[[], dict],
                  check: Callable[[dict], bool] | None = None) -> tuple[dict, bool]:
    """The arrays ``build()`` returns (a dict with the keys ``names``), from
    ``<cache>/<folder_name>/<key()>.npz`` when it holds them; returns (arrays, whether they came
    from the cache). What is read is checked (``check``: whether the arrays are what ``build``
    would give, their dtypes, shapes and ranges); an entry that cannot be read, lacks one of
    ``names`` or fails ``check`` is deleted and built again. The key is computed only when the
    cache is on; the folder keeps at most :data:`MAX_ARRAYS_BYTES`."""
    import numpy as np

    root = cache_root()
    if root is None:
        return build(), False
    entry = root / folder_name / f"{key()}.npz"

    def load():
        with np.load(entry, allow_pickle=False) as stored:
            if set(stored.files) != set(names):
                return None
            arrays = {name: stored[name] for name in names}
        return arrays if check is None or check(arrays) else None

    arrays = _read_entry(entry, load)
    if arrays is not None:
        return arrays, True
    arrays = build()

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez(handle, **{name: np.asarray(arrays[name]) for name in names})

    if _write_entry(entry, save):
        _prune(entry.parent, MAX_ARRAYS_BYTES)
    return arrays, False


# ---- entries ----------------------------------------------------------------------------------
# An entry is a regular file of the cache folder, read whole or not at all. Only a regular file
# counts: a symlink, a folder or a special file (a FIFO, a device) in its place is neither read
# nor written (a FIFO would block a read, a link would send the write elsewhere). Every failure
# to read or write one is a miss: the cache only ever saves time, and a command never fails or
# waits because of it.


def _is_regular(entry: Path) -> bool | None:
    """True for a regular file, False for anything else in its place, None when there is nothing
    (or nothing that can be looked at)."""
    import stat

    try:
        return stat.S_ISREG(os.lstat(entry).st_mode)
    except OSError:
        return None


def _read_entry(entry: Path, load: Callable):
    """``load()`` of the regular file ``entry``, or None (missing, not a regular file, unreadable,
    damaged: a damaged one is deleted)."""
    if not _is_regular(entry):
        return None
    try:
        value = load()
    except Exception:  # noqa: BLE001 - whatever a damaged entry makes a reader raise (zip, header, memory) is a miss
        value = None
    try:
        if value is None:
            entry.unlink()
        else:
            os.utime(entry)  # read now: the last to be pruned
    except OSError:
        pass
    return value


def _write_entry(entry: Path, save: Callable[[Path], None]) -> bool:
    """Write ``entry`` by ``save(temporary path)`` and a rename, at once (not at the end of the
    command's transaction); skipped when something other than a regular file is in its place or
    the folder cannot be written. Returns whether it was written."""
    from .fileio import atomic_path

    if _is_regular(entry) is False:
        return False
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(entry, immediate=True) as tmp:
            save(tmp)
        return True
    except (OSError, InputError, ValueError):
        return False  # a cache that cannot be written only costs the time it would have saved


def _prune(folder: Path, max_bytes: int) -> None:
    """Delete the entries of ``folder`` read longest ago until it holds at most ``max_bytes``
    (the newest, just written, always stays)."""
    try:
        entries = [(info.st_mtime, info.st_size, item) for item, info in
                   ((item, item.stat()) for item in folder.iterdir() if _is_regular(item) and not item.name.startswith("."))]
        total = sum(size for _, size, _ in entries)
        for _, size, item in sorted(entries)[:-1]:
            if total <= max_bytes:
                break
            item.unlink(missing_ok=True)
            total -= size
    except OSError:
        pass
