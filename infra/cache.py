"""sinroute's cache: a folder of entries computed once and read again, never stale, never in the way.

The folder is ``$SINROUTE_CACHE_DIR``, else ``$XDG_CACHE_HOME/sinroute``, else
``~/.cache/sinroute`` (``SINROUTE_NO_CACHE=1`` turns the cache off). Its users key their entries
on everything an entry depends on (its inputs' bytes, the code that computes it and the versions
of the libraries it uses), so a key never goes stale: the cities of :mod:`maps.citycache`
(``cities``) and the arrays of :func:`cached_arrays` (the tracer's planar faces and edges,
``traced``). An entry that cannot be read (cut, edited) is deleted and computed again. Writing
is atomic, and a cache that cannot be written (a read-only home) is skipped: it only ever saves
time. Every folder is safe to delete at any time.
"""

from __future__ import annotations

import functools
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


def hash_file(digest, path: Path) -> None:
    """Feed the name and the bytes of ``path`` into ``digest`` (a hashlib object)."""
    digest.update(str(path.name).encode() + b"\0")
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)


#: The most each folder of :func:`cached_arrays` (``traced``) holds [bytes]; past it, the
#: entries read longest ago are deleted (and computed again when needed).
MAX_ARRAYS_BYTES = 2_000_000_000


@functools.cache
def library_version(library: str) -> str:
    """The installed version of ``library``, or "none"."""
    from importlib import metadata

    try:
        return metadata.version(library)
    except metadata.PackageNotFoundError:
        return "none"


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

    arrays = read_entry(entry, load)
    if arrays is not None:
        return arrays, True
    arrays = build()

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.savez(handle, **{name: np.asarray(arrays[name]) for name in names})

    if write_entry(entry, save):
        prune(entry.parent, MAX_ARRAYS_BYTES)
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


def read_entry(entry: Path, load: Callable):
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


def write_entry(entry: Path, save: Callable[[Path], None]) -> bool:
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


def prune(folder: Path, max_bytes: int) -> None:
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
