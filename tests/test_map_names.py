"""The map-name grammar (``jaxplan.env.map_names``): each form parsed by hand-worked examples,
None for the other forms, one clear error for a name of its form that breaks a rule."""

import pytest

from jaxplan.env import constants as C
from jaxplan.env import random_maps
from jaxplan.env.map_names import SEEDED_HAZARDS, SEEDED_WALLS, SeededMaps, parse_random, parse_seeded, parse_suite

OTHER_FORMS = ["paper-5x5", "S.G", "maps/my-map.txt", "suite-8x8-0", "seeded-8x8", "random-8x8", "random-8", ""]


def test_random_names():
    assert parse_random("random-8x8") == ((8, 8), (8, 8))
    assert parse_random("random-4x6-8x10") == ((4, 6), (8, 10))
    assert random_maps.random_map_shape("random-4x6-8x10") == (8, 10)
    assert random_maps.random_map_min_shape("random-4x6-8x10") == (4, 6)
    for name in OTHER_FORMS:
        if name != "random-8x8":
            assert parse_random(name) is None, name
    assert parse_random(None) is None  # type: ignore[arg-type]


def test_seeded_names():
    assert parse_seeded("seeded-8x8") == SeededMaps((8, 8), SEEDED_WALLS, SEEDED_HAZARDS) == ((8, 8), 0.2, 0.1)
    assert parse_seeded("seeded-6x7:walls=0.3") == SeededMaps((6, 7), 0.3, 0.1)
    assert parse_seeded("seeded-6x7:hazards=0:walls=0.25") == SeededMaps((6, 7), 0.25, 0.0)
    for name in OTHER_FORMS:
        if name != "seeded-8x8":
            assert parse_seeded(name) is None, name


@pytest.mark.parametrize(
    "name,message",
    [
        ("seeded-8", "rule: seeded-HxW[:walls=P][:hazards=P]"),
        ("seeded-1x1", f"rule: {C.MIN_SIZE} <= H, W <= {C.MAX_SIZE} with at least 2 cells"),
        (f"seeded-{C.MAX_SIZE + 1}x4", "with at least 2 cells"),
        ("seeded-8x8:trees=0.1", "unknown option 'trees'"),
        ("seeded-8x8:walls=lots", "walls='lots' is not a number"),
        ("seeded-8x8:walls=0.9:hazards=0.2", "walls + hazards < 1"),
        ("seeded-8x8:walls=-0.1", "walls >= 0"),
    ],
)
def test_seeded_names_that_break_a_rule(name, message):
    with pytest.raises(ValueError, match=r"^map: ") as e:
        parse_seeded(name)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_suite_names():
    assert parse_suite("suite-8x8-0") == (8, 0)
    assert parse_suite("suite-16x16-7") == (16, 7)
    assert parse_suite("suite-8x10-0") is None  # suite maps are square
    for name in OTHER_FORMS:
        if name != "suite-8x8-0":
            assert parse_suite(name) is None, name
