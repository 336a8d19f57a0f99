"""The city cache (infra.cache): a second read of a slow source comes from the cache, equal to
the first; an edited input, other options or other reader code make another key; a damaged
entry is rebuilt; SINROUTE_NO_CACHE turns it off; a cache that cannot be written costs nothing."""

import json

import numpy as np
import pytest

from infra import cache
from maps import citycache
from infra.errors import InputError
from maps.sources import SourceOptions, city_from_sources


def _geojson(path, height=20.0):
    ring = [[10.40, 43.72], [10.4003, 43.72], [10.4003, 43.7203], [10.40, 43.7203], [10.40, 43.72]]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"height": height}, "geometry": {"type": "Polygon", "coordinates": [ring]}}]}))
    return path


def _same(a, b):
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices) and np.array_equal(a.mesh.faces, b.mesh.faces)
    assert np.array_equal(a.face_material, b.face_material) and a.materials == b.materials
    assert np.array_equal(a.face_building, b.face_building)
    assert np.array_equal(a.building_height_m, b.building_height_m)
    assert (a.crs, a.origin, a.name, a.report) == (b.crs, b.origin, b.name, b.report)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.setenv("SINROUTE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("SINROUTE_NO_CACHE", raising=False)
    return tmp_path / "cache" / "cities"


def test_second_read_comes_from_the_cache_and_equals_the_first(tmp_path, folder):
    source = _geojson(tmp_path / "b.geojson")
    first = city_from_sources([str(source)])
    assert len(list(folder.glob("*.ply"))) == 1
    calls = []
    city, hit = citycache.cached_city([source], {"kind": "geojson", "sources": [str(source)],
                                            **__import__("dataclasses").asdict(SourceOptions())},
                                  lambda: calls.append(1))
    assert hit and not calls
    _same(first, city)
    _same(first, city_from_sources([str(source)]))


def test_an_edited_input_or_other_options_are_another_key(tmp_path, folder):
    source = _geojson(tmp_path / "b.geojson")
    city_from_sources([str(source)])
    _geojson(source, height=30.0)
    assert city_from_sources([str(source)]).building_height_m.tolist() == [30.0]
    assert "brick" in city_from_sources([str(source)], SourceOptions(material="brick")).materials
    assert len(list(folder.glob("*.ply"))) == 3
    key = citycache.city_key([source], {"a": 1})
    assert key != citycache.city_key([source], {"a": 2})


def test_the_readers_code_is_in_the_key(tmp_path, folder, monkeypatch):
    source = _geojson(tmp_path / "b.geojson")
    before = citycache.city_key([source], {})
    monkeypatch.setattr(citycache, "_code_digest", lambda: "another version of sinroute")
    assert citycache.city_key([source], {}) != before


def test_a_damaged_entry_is_rebuilt(tmp_path, folder):
    source = _geojson(tmp_path / "b.geojson")
    first = city_from_sources([str(source)])
    (entry,) = folder.glob("*.ply")
    entry.write_bytes(entry.read_bytes()[:200])
    _same(first, city_from_sources([str(source)]))
    assert entry.stat().st_size > 200


def test_bad_inputs_are_never_cached_and_the_cache_can_be_off_or_unwritable(tmp_path, folder, monkeypatch):
    bad = tmp_path / "bad.geojson"
    bad.write_text("{")
    with pytest.raises(InputError):
        city_from_sources([str(bad)])
    assert not list(folder.glob("*.ply"))
    source = _geojson(tmp_path / "b.geojson")
    monkeypatch.setenv("SINROUTE_NO_CACHE", "1")
    city_from_sources([str(source)])
    assert not folder.exists() or not list(folder.glob("*.ply"))
    monkeypatch.delenv("SINROUTE_NO_CACHE")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SINROUTE_CACHE_DIR", str(blocker))
    assert city_from_sources([str(source)]).num_buildings == 1


def test_cached_arrays_are_read_back_and_rebuilt_when_their_layout_changed(tmp_path, folder, monkeypatch):
    """cached_arrays: a second call reads what the first built (equal, without building); an entry
    without one of the names asked for is built again; a city's content key follows every array
    of the city; a cache folder that cannot be written still returns the arrays."""
    calls = []

    def build():
        calls.append(1)
        return {"a": np.arange(5.0), "b": np.array([True, False])}

    first, hit = cache.cached_arrays("probe", lambda: "k", ("a", "b"), build)
    again, hit_again = cache.cached_arrays("probe", lambda: "k", ("a", "b"), build)
    assert (hit, hit_again, len(calls)) == (False, True, 1)
    assert all(np.array_equal(first[n], again[n]) and first[n].dtype == again[n].dtype for n in "ab")
    wider, hit = cache.cached_arrays("probe", lambda: "k", ("a", "b", "c"), lambda: {**build(), "c": np.zeros(1)})
    assert not hit and len(calls) == 2 and set(wider) == {"a", "b", "c"}

    city = city_from_sources([str(_geojson(tmp_path / "b.geojson"))])
    key = citycache.content_key(city, "probe")
    assert citycache.content_key(city, "probe") == key != citycache.content_key(city, "other")
    for change in (lambda: city.mesh.vertices.__setitem__((0, 2), city.mesh.vertices[0, 2] + 1.0),
                   lambda: city.face_building.__setitem__(0, city.face_building[0] + 1),
                   lambda: city.face_material.__setitem__(0, 1)):  # (an index that is not valid, only other bytes)
        change()
        assert citycache.content_key(city, "probe") != key
        key = citycache.content_key(city, "probe")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SINROUTE_CACHE_DIR", str(blocker))
    assert cache.cached_arrays("probe", lambda: "k", ("a", "b"), build)[1] is False and len(calls) == 3


def test_a_cache_entry_that_is_not_a_regular_file_is_neither_read_nor_written(tmp_path, folder):
    """A folder, a symlink (to a file elsewhere, or dangling) or a FIFO where an entry would be:
    the arrays are built, nothing is read from it (a FIFO would block) nor written through it; an
    entry that fails the caller's check is built again and replaced."""
    import os

    traced = tmp_path / "cache" / "probe"
    traced.mkdir(parents=True)
    elsewhere = tmp_path / "elsewhere.npz"
    elsewhere.write_bytes(b"someone else's file")
    (traced / "dir.npz").mkdir()
    (traced / "link.npz").symlink_to(elsewhere)
    (traced / "dangling.npz").symlink_to(tmp_path / "nowhere.npz")
    os.mkfifo(traced / "fifo.npz")

    def build():
        return {"a": np.arange(3.0)}

    for name in ("dir", "link", "dangling", "fifo"):
        arrays, hit = cache.cached_arrays("probe", lambda: name, ("a",), build)
        assert not hit and np.array_equal(arrays["a"], np.arange(3.0))
    assert elsewhere.read_bytes() == b"someone else's file" and not (tmp_path / "nowhere.npz").exists()
    assert (traced / "dir.npz").is_dir() and (traced / "fifo.npz").is_fifo()

    calls = []
    cache.cached_arrays("probe", lambda: "checked", ("a",), build)
    arrays, hit = cache.cached_arrays("probe", lambda: "checked", ("a",), lambda: calls.append(1) or build(),
                                      check=lambda stored: stored["a"].dtype == np.int64)  # refuses what is stored
    assert not hit and calls == [1]


def test_cache_entries_are_written_at_once_and_the_folder_is_pruned(tmp_path, folder, monkeypatch):
    """Inside a command's output transaction a cache entry is in place at once (deleting the
    cache folder mid-command cannot fail the command's own outputs); past the folder's bound, the
    entries read longest ago go first."""
    import os

    from infra.fileio import output_transaction

    with output_transaction():
        cache.cached_arrays("probe", lambda: "now", ("a",), lambda: {"a": np.zeros(1000)})
        assert (tmp_path / "cache" / "probe" / "now.npz").is_file()
    monkeypatch.setattr(cache, "MAX_ARRAYS_BYTES", 20_000)
    for index, key in enumerate(("old", "mid", "new")):
        cache.cached_arrays("probe", lambda: key, ("a",), lambda: {"a": np.zeros(1000)})  # 8 kB each
        os.utime(tmp_path / "cache" / "probe" / f"{key}.npz", (1000 + index, 1000 + index))
    os.utime(tmp_path / "cache" / "probe" / "now.npz", (2000, 2000))
    cache.cached_arrays("probe", lambda: "last", ("a",), lambda: {"a": np.zeros(1000)})
    left = sorted(p.stem for p in (tmp_path / "cache" / "probe").glob("*.npz"))
    assert left == ["last", "now"]
    monkeypatch.setattr(citycache, "MAX_CITIES_BYTES", 1)  # the cities' folder is bounded too
    city_from_sources([str(_geojson(tmp_path / "a.geojson"))])
    city_from_sources([str(_geojson(tmp_path / "b.geojson", height=30.0))])
    assert len(list(folder.glob("*.ply"))) == 1  # the last one written stays
