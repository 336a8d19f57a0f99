import math

import pytest

from infra.errors import InputError
from maps.materials import MATERIALS, fixed_material, get_material, material_from_dict, material_to_dict


def test_itu_concrete_at_28ghz():
    concrete = MATERIALS["concrete"]
    assert concrete.relative_permittivity(28e9) == pytest.approx(5.24)
    assert concrete.conductivity_s_per_m(28e9) == pytest.approx(0.0462 * 28**0.7822)
    assert concrete.is_valid_at(28e9) and not concrete.is_valid_at(200e9)


def test_papers_concrete_is_fixed():
    paper = MATERIALS["paper_concrete"]
    for f in (3.5e9, 28e9, 60e9):
        assert paper.relative_permittivity(f) == 7.0 and paper.conductivity_s_per_m(f) == 0.015


def test_complex_permittivity_itu_p2040_eq_9b():
    eta = MATERIALS["paper_concrete"].complex_relative_permittivity(28e9)
    assert eta.real == 7.0
    assert eta.imag == pytest.approx(-0.015 / (8.8541878128e-12 * 2 * math.pi * 28e9))


@pytest.mark.parametrize("name", ["concrete", "brick", "wood", "glass", "metal", "marble", "medium_dry_ground"])
def test_table_has_the_named_materials(name):
    assert get_material(name).name == name


def test_ground_types_follow_frequency():
    wet = MATERIALS["wet_ground"]
    assert wet.relative_permittivity(1e9) == pytest.approx(30.0)
    assert wet.relative_permittivity(10e9) == pytest.approx(30.0 * 10**-0.4)


def test_unknown_material():
    with pytest.raises(InputError, match="unknown material 'cheese'; known: .*concrete"):
        get_material("cheese")


def test_dict_round_trip_with_unbounded_range():
    material = fixed_material("x", 5.0, 0.1, thickness_m=0.3)
    data = material_to_dict(material)
    assert data["f_max_ghz"] is None
    assert material_from_dict(data) == material
