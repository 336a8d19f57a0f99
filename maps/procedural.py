"""Seeded procedural cities.

``pisa-like`` imitates the 1 km x 1 km of Pisa that the paper traced: an irregular street grid
whose blocks are split into lots, building heights from 1 m to 56 m skewed low (most between
8 m and 25 m, a log-normal with median 14 m), one 56 m round tower (the Leaning Tower is 15.5 m
across) on an open square, and a few open squares (piazzas) where the default scenario puts its
base stations. Everything random comes from one ``numpy.random.Generator`` seeded by ``seed``,
so the same seed gives the same city, byte for byte, on every machine.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from .city import City
from infra.errors import InputError
from .footprints import Footprint, city_from_footprints
from .presets import PISA_LIKE, PISA_TOWER_LONLAT, PRESETS, CityPreset, Square  # noqa: F401 (re-exported)


def _street_lines(rng: np.random.Generator, preset: CityPreset) -> list[tuple[float, float]]:
    """(centre, width) of streets along one axis, from 0 to size_m, jittered by the seed."""
    streets = []
    position = 0.0
    while position < preset.size_m:
        width = rng.uniform(*preset.street_width_m)
        streets.append((position, width))
        position += rng.uniform(*preset.block_pitch_m)
    streets.append((preset.size_m, rng.uniform(*preset.street_width_m)))
    return streets


def _blocks(rng: np.random.Generator, preset: CityPreset) -> list[Polygon]:
    xs = _street_lines(rng, preset)
    ys = _street_lines(rng, preset)
    blocks = []
    for (x0, wx0), (x1, wx1) in zip(xs[:-1], xs[1:]):
        for (y0, wy0), (y1, wy1) in zip(ys[:-1], ys[1:]):
            left, right = max(x0 + wx0 / 2, 0.0), min(x1 - wx1 / 2, preset.size_m)
            bottom, top = max(y0 + wy0 / 2, 0.0), min(y1 - wy1 / 2, preset.size_m)
            if right - left > 8 and top - bottom > 8:
                blocks.append(box(left, bottom, right, top))
    return blocks


def _lots(rng: np.random.Generator, block: Polygon, preset: CityPreset) -> list[Polygon]:
    """Split a block into lots along its long side, each lot in two rows when the block is deep."""
    x0, y0, x1, y1 = block.bounds
    along_x = (x1 - x0) >= (y1 - y0)
    length, depth = (x1 - x0, y1 - y0) if along_x else (y1 - y0, x1 - x0)
    cuts = [0.0]
    while cuts[-1] < length:
        cuts.append(min(cuts[-1] + rng.uniform(*preset.lot_width_m), length))
    if length - cuts[-2] < preset.lot_width_m[0] / 2 and len(cuts) > 2:
        cuts.pop(-2)
    rows = [(0.0, depth)] if depth < 45 else [(0.0, depth / 2), (depth / 2, depth)]
    lots = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        for r0, r1 in rows:
            if along_x:
                lots.append(box(x0 + a, y0 + r0, x0 + b, y0 + r1))
            else:
                lots.append(box(x0 + r0, y0 + a, x0 + r1, y0 + b))
    return lots


def _height(rng: np.random.Generator, preset: CityPreset) -> float:
    if rng.random() < preset.low_building_fraction:
        return float(rng.uniform(preset.height_min_m, 5.0))
    height = preset.height_median_m * np.exp(preset.height_sigma * rng.standard_normal())
    return float(np.clip(height, preset.height_min_m, preset.height_max_m))


def procedural_city(preset: str | CityPreset = "pisa-like", seed: int = 0,
                    origin_lonlat: tuple[float, float] | None = None) -> City:
    """Generate a seeded procedural city.

    Parameters
    ----------
    preset : str or CityPreset
        A name from :data:`PRESETS` or a preset object.
    seed : int
        Seed of the random generator; the same seed gives the same city.
    origin_lonlat : (lon, lat), optional
        Place the city's local (0, 0) there (``--origin-lonlat``), instead of the preset's place.

    Returns
    -------
    City
        Buildings (material ``preset.building_material``) and a ground plane over
        [0, size_m] x [0, size_m] (material ``preset.ground_material``), in a local frame placed
        on Earth (``crs``: the UTM zone, ``origin``: the frame's (0, 0) in it): at
        ``origin_lonlat``, else where the preset says (the pisa-like city's tower on the Leaning
        Tower of Pisa); no CRS for a preset without a place.
    """
    name = preset if isinstance(preset, str) else "custom"
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise InputError(f"unknown city preset {preset!r}; known: {', '.join(sorted(PRESETS))}", key="preset")
        preset = PRESETS[preset]
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}", key="seed")
    from dataclasses import asdict

    from .citycache import cached_city

    options = {"procedural": asdict(preset), "name": name, "seed": int(seed),
               "origin_lonlat": None if origin_lonlat is None else [float(v) for v in origin_lonlat]}
    city, _ = cached_city([], options, lambda: _generate(preset, name, int(seed), origin_lonlat))
    return city


def _generate(preset: CityPreset, name: str, seed: int, origin_lonlat) -> City:
    rng = np.random.default_rng(seed)

    open_space = shapely.union_all([Point(s.x_m, s.y_m).buffer(s.radius_m, 32) for s in preset.squares])
    footprints, heights = [], []
    dropped_small = 0
    for block in _blocks(rng, preset):
        for lot in _lots(rng, block, preset):
            setback = rng.uniform(*preset.setback_m)
            height = _height(rng, preset)
            empty = rng.random() < preset.empty_lot_fraction
            footprint = lot.buffer(-setback, join_style="mitre") if setback > 0 else lot
            if empty or footprint.is_empty:
                continue
            footprint = footprint.difference(open_space)
            for part in getattr(footprint, "geoms", [footprint]):
                if isinstance(part, Polygon) and part.area >= 20.0:
                    footprints.append(shapely.set_precision(part, 0.01))
                    heights.append(round(height, 2))
                elif not part.is_empty:
                    dropped_small += 1

    footprints = [Footprint(p, h, rule="procedural", material=preset.building_material)
                  for p, h in zip(footprints, heights)]
    tower = Point(*preset.tower_xy_m).buffer(preset.tower_radius_m, 16)
    footprints.append(Footprint(tower, preset.tower_height_m, rule="tower", material=preset.building_material))

    report = {
        "source": "procedural",
        "preset": name,
        "seed": int(seed),
        "tower": {"x_m": preset.tower_xy_m[0], "y_m": preset.tower_xy_m[1], "height_m": preset.tower_height_m},
        "open_squares": [s.name for s in preset.squares],
        "dropped_slivers": dropped_small,
    }
    crs, origin = _place(preset, origin_lonlat)
    if crs is not None:
        report["placed"] = ("at --origin-lonlat" if origin_lonlat is not None else
                            f"local ({preset.place[2]:g}, {preset.place[3]:g}) m at lon {preset.place[0]}, lat "
                            f"{preset.place[1]}")
    return city_from_footprints(footprints, window=box(0.0, 0.0, preset.size_m, preset.size_m),
                                ground_material=preset.ground_material, report=report,
                                crs=crs, origin=origin, name=f"{name} seed {seed}")


def _place(preset: CityPreset, origin_lonlat) -> tuple[str | None, tuple[float, float] | None]:
    """(crs, origin) of a procedural city: its local frame in the UTM zone of its place."""
    from .geo import frame_for_lonlat

    if origin_lonlat is not None:
        frame = frame_for_lonlat(*origin_lonlat)
        return frame.crs, frame.origin
    if preset.place is None:
        return None, None
    lon, lat, x_m, y_m = preset.place
    frame = frame_for_lonlat(lon, lat)
    return frame.crs, (frame.origin[0] - x_m, frame.origin[1] - y_m)
