"""Sets of maps (``jaxplan.env.mapset.MapSet``): from batched params and back, BFS lengths,
fingerprints and ASCII files of maps."""

import jax
import numpy as np
import pytest

from jaxplan import planning
from jaxplan.env import random_params
from jaxplan.env.mapset import MapSet

pytestmark = pytest.mark.xdist_group("mapset")  # one worker: the module's maps (``maps``) are drawn once


@pytest.fixture(scope="module")
def maps():
    keys = jax.random.split(jax.random.key(0), 12)
    return MapSet.from_params(jax.jit(jax.vmap(lambda k: random_params(k, (5, 6))))(keys), seed=0)


def test_from_params_and_back_keeps_every_map(maps):
    assert len(maps) == 12 and maps.shape == (5, 6) and maps.name == "5x6" and maps.info == {"seed": 0}
    back = MapSet.from_params(maps.params(max_steps=7))
    for a in ("cells", "start", "goal"):
        np.testing.assert_array_equal(getattr(back, a), getattr(maps, a))
    assert int(maps.params(max_steps=7).max_steps[3]) == 7 and maps.fingerprint == back.fingerprint


def test_bfs_lengths_are_the_oracles(maps):
    want = jax.vmap(lambda m: planning.bfs_distances(m)[m.start[0], m.start[1]])(maps.params())
    np.testing.assert_array_equal(maps.bfs, np.asarray(want))
    assert (maps.bfs >= 1).all()  # random_params maps are reachable


def test_map_keys_tell_maps_apart(maps):
    keys = maps.map_keys()
    assert len(set(keys)) == len(maps)
    twice = MapSet(np.concatenate([maps.cells] * 2), np.concatenate([maps.start] * 2), np.concatenate([maps.goal] * 2))
    assert len(set(twice.map_keys())) == len(maps)


def test_ascii_files_round_trip_and_bad_files_are_refused(maps, tmp_path):
    path = tmp_path / "suite.txt"
    path.write_text("; a comment line\n\n" + "\n\n".join(f"; map {i}\n{t}" for i, t in enumerate(maps.ascii())) + "\n")
    back = MapSet.load_ascii(path, source="suite")
    assert back.fingerprint == maps.fingerprint and back.info == {"source": "suite"}
    mixed = tmp_path / "mixed.txt"
    mixed.write_text("S..G\n\n....\nS..G\n")  # a 1x4 map and a 2x4 map
    with pytest.raises(ValueError, match="shape"):
        MapSet.load_ascii(mixed)
    broken = tmp_path / "broken.txt"
    broken.write_text("S#G\n")
    with pytest.raises(ValueError, match="unreachable"):
        MapSet.load_ascii(broken)
