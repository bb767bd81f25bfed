"""Degraded links: communication range and link drops in the world's map fusion."""

from __future__ import annotations

import numpy as np
import pytest

from agents.explore import Explorer
from agents.policies import make_policy
from world.grid import FREE, OCCUPIED, UNKNOWN
from world.maps import GroundTruth, load_map
from world.sim import World, WorldConfig


def corridor() -> GroundTruth:
    """A 5 x 60 corridor walled all round."""
    cells = np.full((5, 60), FREE, dtype=np.uint8)
    cells[0, :] = cells[-1, :] = cells[:, 0] = cells[:, -1] = OCCUPIED
    return GroundTruth(cells, 0.1, "corridor")


def known(w: World, u: int) -> np.ndarray:
    return w.local_map(u) != UNKNOWN


def test_robots_out_of_range_keep_their_maps_apart_and_merge_when_they_meet() -> None:
    truth = corridor()
    w = World(truth, [(2, 3), (2, 56)], WorldConfig(sensor_range=4, comm_range=10.0))
    mine, theirs = known(w, 0), known(w, 1)
    assert (mine & ~theirs).any() and (theirs & ~mine).any()  # each knows its own end only
    assert not w.linked(0, 1)
    assert (w.fused != UNKNOWN).sum() == (mine | theirs).sum()  # the fused map (coverage) has both
    for c in range(4, 50):  # robot 0 drives towards robot 1
        w.move(0, (2, c))
        w.end_step()
    assert w.linked(0, 1)
    assert np.array_equal(w.local_map(0), w.local_map(1))  # within range: everything either knew, both know


def test_unlimited_links_share_every_step() -> None:
    truth = corridor()
    w = World(truth, [(2, 3), (2, 56)], WorldConfig(sensor_range=4))
    assert w.linked(0, 1) and np.array_equal(w.local_map(0), w.local_map(1))


def test_drop_rate_one_cuts_every_link_and_drops_are_seeded() -> None:
    truth = corridor()
    w = World(truth, [(2, 3), (2, 5)], WorldConfig(sensor_range=4, drop_rate=1.0))
    assert not w.linked(0, 1) and not np.array_equal(w.local_map(0), w.local_map(1))

    def groups(seed: int) -> list[list[int]]:
        w = World(truth, [(2, 3), (2, 5), (2, 7), (2, 9)], WorldConfig(sensor_range=4, drop_rate=0.5, link_seed=seed))
        out = []
        for _ in range(20):
            w.end_step()
            out.append(w.groups.tolist())
        return out

    assert groups(1) == groups(1)
    assert groups(1) != groups(2)


def test_bad_link_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="drop_rate"):
        World(corridor(), [(2, 3)], WorldConfig(drop_rate=1.5))


@pytest.mark.slow
def test_degraded_links_cost_overlap_but_exploration_completes(room_yaml) -> None:
    truth = load_map(room_yaml)
    runs = {}
    for name, cfg in {"full": WorldConfig(), "range 40": WorldConfig(comm_range=40.0),
                      "drops 0.5": WorldConfig(drop_rate=0.5, link_seed=3)}.items():
        w = World(truth, [(60, 60), (150, 150)], cfg)
        runs[name] = Explorer(w, [make_policy("cost_function") for _ in range(2)]).run().to_dict()
        assert runs[name]["coverage"] >= 0.98, name
    assert runs["range 40"]["overlap"] > runs["full"]["overlap"]
    assert runs["drops 0.5"]["d98"] != runs["full"]["d98"]
