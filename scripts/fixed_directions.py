"""How far the action -> frontier rule alone goes: every pair of fixed directions on Table I.

Each robot always "outputs" one constant direction; the rule
(:func:`agents.observation.select_frontier`) and the usual re-decision schedule do
the rest. A scale for the learned actors: an actor that beats the best fixed pair has
learned more than a heading. Prints the best pairs (mean D98, S_o over Table I's
seeds) and the median over all pairs.

    python scripts/fixed_directions.py [--directions 6] [--info-weight 0.02] [--seeds 5]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import numpy as np

from agents.explore import Explorer
from agents.navigation import cell_of, survey
from agents.observation import DIRECTION_WEIGHT, select_frontier
from agents.policies.base import Decision, Observation, Policy
from world.maps import jittered_starts, load_map
from world.sim import World

ROOM = Path(__file__).resolve().parents[2] / "shared" / "maps" / "explore-bench" / "room.yaml"
STARTS = [(60, 60), (150, 150)]


class FixedDirection(Policy):
    """The learned policies' rule with a constant action."""

    def __init__(self, action: float, direction_weight: float, info_weight: float) -> None:
        super().__init__(5)
        self.action, self.direction_weight, self.info_weight = action, direction_weight, info_weight

    def decide(self, obs: Observation) -> Decision | None:
        s = survey(obs.known, obs.pose, self.min_frontier_size)
        k = select_frontier(s, obs.pose, self.action, self.direction_weight, self.info_weight)
        return None if k is None else self.go_to(s, cell_of(int(s.cluster_goal[k]), obs.known.shape))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, default=ROOM)
    p.add_argument("--directions", type=int, default=6, help="directions per robot, evenly spaced from -pi")
    p.add_argument("--direction-weight", type=float, default=DIRECTION_WEIGHT)
    p.add_argument("--info-weight", type=float, default=0.0)
    p.add_argument("--seeds", type=int, default=5, help="Table I's seeds: 0 the paper's starts, k > 0 jittered")
    p.add_argument("--top", type=int, default=5)
    a = p.parse_args()
    truth = load_map(a.map)
    angles = [-np.pi + 2 * np.pi * k / a.directions for k in range(a.directions)]
    rows = []
    for a0, a1 in itertools.product(angles, angles):
        d98, overlap = [], []
        for seed in range(a.seeds):
            world = World(truth, jittered_starts(truth, STARTS, seed))
            pols = [FixedDirection(x, a.direction_weight, a.info_weight) for x in (a0, a1)]
            m = Explorer(world, pols).run().metrics
            d98.append(np.nan if m["d98"] is None else m["d98"])
            overlap.append(m["overlap"])
        rows.append((float(np.mean(d98)), float(np.mean(overlap)), a0, a1))
    rows.sort(key=lambda r: (np.isnan(r[0]), r[0]))
    print(f"{truth.name}, info weight {a.info_weight}, {a.directions}x{a.directions} pairs, {a.seeds} seeds")
    print("| robot 0 direction | robot 1 direction | mean D98 | mean S_o |\n|---|---|---|---|")
    for d98, ov, a0, a1 in rows[: a.top]:
        print(f"| {a0:+.2f} | {a1:+.2f} | {d98:.1f} | {100 * ov:.1f}% |")
    print(f"median mean D98 over all pairs: {np.nanmedian([r[0] for r in rows]):.1f}")


if __name__ == "__main__":
    main()
