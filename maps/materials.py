"""Radio materials: the ITU-R P.2040 table and fixed-value materials.

ITU-R P.2040-3, Table 3, models each material's relative permittivity and conductivity as
power laws of frequency, valid over a stated range:

    eps_r = a * f_ghz ** b        sigma [S/m] = c * f_ghz ** d

Besides the ITU entries the table holds the paper's building material
(``paper_concrete``: eps_r 7, sigma 0.015 S/m at every frequency). Materials read from other
tools (InSite's ``DielectricLayer``) are made with :func:`fixed_material`.

Each face of a :class:`maps.city.City` names one of these materials; the tracer looks the
name up here at the scenario's frequency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from infra.errors import InputError


@dataclass(frozen=True)
class Material:
    """One radio material.

    Attributes
    ----------
    name : str
        Key of the material (``concrete``, ``paper_concrete``, ...).
    a, b : float
        ``eps_r = a * f_ghz ** b`` (relative permittivity, unitless).
    c, d : float
        ``sigma = c * f_ghz ** d`` [S/m].
    f_min_ghz, f_max_ghz : float
        Frequency range over which the model is valid [GHz].
    thickness_m : float or None
        Slab thickness [m]; ``None`` means a half-space.
    source : str
        Where the numbers come from.
    """

    name: str
    a: float
    b: float
    c: float
    d: float
    f_min_ghz: float
    f_max_ghz: float
    thickness_m: float | None = None
    source: str = "ITU-R P.2040-3 Table 3"

    def relative_permittivity(self, frequency_hz: float) -> float:
        """Real relative permittivity eps_r at ``frequency_hz`` [Hz] (unitless)."""
        return self.a * (self._f_ghz(frequency_hz) ** self.b)

    def conductivity_s_per_m(self, frequency_hz: float) -> float:
        """Conductivity sigma at ``frequency_hz`` [Hz], in [S/m]."""
        return self.c * (self._f_ghz(frequency_hz) ** self.d)

    def complex_relative_permittivity(self, frequency_hz: float) -> complex:
        """eta = eps_r - j sigma / (eps_0 omega), ITU-R P.2040 eq. (9b)."""
        eps_0 = 8.8541878128e-12
        omega = 2.0 * math.pi * frequency_hz
        return complex(
            self.relative_permittivity(frequency_hz),
            -self.conductivity_s_per_m(frequency_hz) / (eps_0 * omega),
        )

    def is_valid_at(self, frequency_hz: float) -> bool:
        """Whether ``frequency_hz`` lies in the range the model was fitted on."""
        return self.f_min_ghz <= frequency_hz / 1e9 <= self.f_max_ghz

    def _f_ghz(self, frequency_hz: float) -> float:
        if not frequency_hz > 0:
            raise InputError(f"frequency must be > 0 Hz, got {frequency_hz}", key="frequency_hz")
        return frequency_hz / 1e9


def fixed_material(
    name: str,
    relative_permittivity: float,
    conductivity_s_per_m: float,
    *,
    thickness_m: float | None = None,
    source: str = "fixed values",
) -> Material:
    """A material whose eps_r and sigma do not depend on frequency."""
    return Material(
        name=name,
        a=float(relative_permittivity),
        b=0.0,
        c=float(conductivity_s_per_m),
        d=0.0,
        f_min_ghz=0.0,
        f_max_ghz=math.inf,
        thickness_m=thickness_m,
        source=source,
    )


_ITU_ROWS = {
    # name: (a, b, c, d, f_min_ghz, f_max_ghz)
    "vacuum": (1.0, 0.0, 0.0, 0.0, 0.001, 100.0),
    "concrete": (5.24, 0.0, 0.0462, 0.7822, 1.0, 100.0),
    "brick": (3.91, 0.0, 0.0238, 0.16, 1.0, 40.0),
    "plasterboard": (2.73, 0.0, 0.0085, 0.9395, 1.0, 100.0),
    "wood": (1.99, 0.0, 0.0047, 1.0718, 0.001, 100.0),
    "glass": (6.31, 0.0, 0.0036, 1.3394, 0.1, 100.0),
    "glass_thz": (5.79, 0.0, 0.0004, 1.658, 220.0, 450.0),
    "ceiling_board": (1.48, 0.0, 0.0011, 1.0750, 1.0, 100.0),
    "ceiling_board_thz": (1.52, 0.0, 0.0029, 1.029, 220.0, 450.0),
    "chipboard": (2.58, 0.0, 0.0217, 0.7800, 1.0, 100.0),
    "plywood": (2.71, 0.0, 0.33, 0.0, 1.0, 40.0),
    "marble": (7.074, 0.0, 0.0055, 0.9262, 1.0, 60.0),
    "floorboard": (3.66, 0.0, 0.0044, 1.3515, 50.0, 100.0),
    "metal": (1.0, 0.0, 1e7, 0.0, 1.0, 100.0),
    "very_dry_ground": (3.0, 0.0, 0.00015, 2.52, 1.0, 10.0),
    "medium_dry_ground": (15.0, -0.1, 0.035, 1.63, 1.0, 10.0),
    "wet_ground": (30.0, -0.4, 0.15, 1.30, 1.0, 10.0),
}

MATERIALS: dict[str, Material] = {
    name: Material(name, *row) for name, row in _ITU_ROWS.items()
}
MATERIALS["paper_concrete"] = fixed_material(
    "paper_concrete", 7.0, 0.015, source="the paper's Table (concrete, eps_r 7, sigma 0.015 S/m)"
)

DEFAULT_MATERIAL = "concrete"


def material_to_dict(material: Material) -> dict:
    """JSON-ready dict of a material (an unbounded frequency range as null)."""
    out = dict(material.__dict__)
    out["f_max_ghz"] = None if math.isinf(material.f_max_ghz) else material.f_max_ghz
    return out


def material_from_dict(data: dict, *, source: str | None = None, key: str | None = None) -> Material:
    """The Material of a :func:`material_to_dict` dict, every field checked (it comes from a file).

    Raises InputError (naming ``source`` and ``key``) for a missing or unknown field, a
    coefficient that is not a finite number, a bad frequency range or thickness.
    """
    fields = tuple(Material.__dataclass_fields__)
    if not isinstance(data, dict):
        raise InputError(f"a material must be an object with {', '.join(fields)}, got {data!r}",
                         source=source, key=key)
    unknown = sorted(set(data) - set(fields))
    missing = [f for f in fields if f not in data and f not in ("thickness_m", "source")]
    if unknown or missing:
        raise InputError(f"a material has the fields {', '.join(fields)}; "
                         + (f"unknown: {', '.join(unknown)}" if unknown else f"missing: {', '.join(missing)}"),
                         source=source, key=key)

    def number(name: str, allowed: str, ok) -> float:
        value = data[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not ok(value):
            raise InputError(f"{name} must be {allowed}, got {value!r}", source=source, key=key)
        return float(value)

    f_min = number("f_min_ghz", "a finite number >= 0 [GHz]", lambda v: v >= 0)
    f_max = math.inf if data["f_max_ghz"] is None else number("f_max_ghz", f"null or a finite number >= {f_min:g} [GHz]",
                                                             lambda v: v >= f_min)
    thickness = None if data.get("thickness_m") is None else number("thickness_m", "null or a finite number > 0 [m]",
                                                                    lambda v: v > 0)
    if not isinstance(data["name"], str) or not isinstance(data.get("source", ""), str):
        raise InputError("a material's name and source must be strings", source=source, key=key)
    return Material(name=data["name"], a=number("a", "a finite number > 0", lambda v: v > 0),
                    b=number("b", "a finite number", lambda v: True),
                    c=number("c", "a finite number >= 0", lambda v: v >= 0),
                    d=number("d", "a finite number", lambda v: True), f_min_ghz=f_min, f_max_ghz=f_max,
                    thickness_m=thickness, **({"source": data["source"]} if "source" in data else {}))


def get_material(name: str, *, source: str | None = None) -> Material:
    """Look a material up by name; an unknown name is an :class:`InputError` listing the known ones."""
    try:
        return MATERIALS[name]
    except KeyError:
        known = ", ".join(sorted(MATERIALS))
        raise InputError(f"unknown material {name!r}; known: {known}", source=source) from None
