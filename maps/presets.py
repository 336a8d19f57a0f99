"""The procedural cities' presets (:mod:`maps.procedural` builds them): plain data, importable
without numpy, shapely or trimesh, so that the command line lists them at once."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Square:
    """An open square kept free of buildings: a disc of ``radius_m`` around (``x_m``, ``y_m``)."""

    name: str
    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class CityPreset:
    """Parameters of a procedural city (all lengths in metres)."""

    size_m: float = 1000.0
    block_pitch_m: tuple[float, float] = (90.0, 170.0)
    street_width_m: tuple[float, float] = (10.0, 22.0)
    lot_width_m: tuple[float, float] = (14.0, 38.0)
    setback_m: tuple[float, float] = (0.0, 3.0)
    height_median_m: float = 14.0
    height_sigma: float = 0.45
    height_min_m: float = 1.0
    height_max_m: float = 50.0
    low_building_fraction: float = 0.06
    empty_lot_fraction: float = 0.08
    tower_xy_m: tuple[float, float] = (230.0, 520.0)
    tower_height_m: float = 56.0
    tower_radius_m: float = 7.75
    squares: tuple[Square, ...] = ()
    building_material: str = "paper_concrete"
    ground_material: str = "concrete"
    #: Where on Earth the city lies: (lon, lat) [deg] of the local point (x, y) [m], or None.
    place: tuple[float, float, float, float] | None = None


#: The Leaning Tower on Piazza dei Miracoli, Pisa (WGS 84 lon, lat [deg]), where the pisa-like
#: city's tower stands: the paper's area, so that the demo's maps open at Pisa.
PISA_TOWER_LONLAT = (10.39659, 43.72297)

PISA_LIKE = CityPreset(
    place=(*PISA_TOWER_LONLAT, 230.0, 520.0),
    squares=(
        Square("piazza dei miracoli", 230.0, 520.0, 70.0),
        Square("site g1", 170.0, 210.0, 30.0),
        Square("site g2", 810.0, 160.0, 30.0),
        Square("site g3", 520.0, 480.0, 30.0),
        Square("site g4", 200.0, 830.0, 30.0),
        Square("site g5", 790.0, 790.0, 30.0),
    )
)

#: A city-scale preset for tiled traces: 5 km x 5 km of the same streets and buildings, with a
#: site every kilometre (25 open squares at (500 + 1000 i, 500 + 1000 j) m) and the tower square.
CITY_5KM_SITES = tuple((500.0 + 1000.0 * i, 500.0 + 1000.0 * j) for j in range(5) for i in range(5))
CITY_5KM = CityPreset(
    size_m=5000.0,
    place=(*PISA_TOWER_LONLAT, 230.0, 520.0),
    squares=(Square("piazza dei miracoli", 230.0, 520.0, 70.0),
             *(Square(f"site s{k + 1}", x, y, 30.0) for k, (x, y) in enumerate(CITY_5KM_SITES))),
)

PRESETS: dict[str, CityPreset] = {"pisa-like": PISA_LIKE, "city-5km": CITY_5KM}
