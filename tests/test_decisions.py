"""Cheap decisions decide as the whole-map ones: each policy against a reference kept here.

The references are the straightforward versions (frontier detection over the whole map,
one full distance field per robot and per attracting cluster, a per-cluster window count
of unknown cells); the policies stop their searches early and count in C, and must give
the very same decisions (goal, path and cost) on half-explored maps.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents._native import lib, ptr
from agents.explore import ExploreConfig, Explorer
from agents.frontiers import detect_frontiers, disk, unknown_within
from agents.gridsearch import Search, distance_field, extract_path
from agents.navigation import Survey, Surveyor, cell_of, count_big_clusters, survey
from agents.observation import block_counts, observation_vector, select_frontier
from agents.policies import Decision, Observation, make_policy
from agents.policies.coordinated import UNREACHABLE_COST, visibility_loss
from world.grid import FREE, UNKNOWN, Cell
from world.maps import load_map, random_starts
from world.sim import World


def ref_survey(known: np.ndarray, pose: Cell, min_size: int = 1) -> Survey:
    """The survey from whole-map frontier detection and one full distance field."""
    fr = detect_frontiers(known)
    dist = distance_field(known, pose)
    costs = dist.ravel()[fr.cells]
    costs[fr.cells == pose[0] * known.shape[1] + pose[1]] = np.inf
    reachable = np.zeros(len(fr), dtype=bool)
    reachable[fr.cluster[np.isfinite(costs)]] = True
    keep = np.flatnonzero(reachable & (fr.sizes >= min_size))
    if keep.size == 0:
        keep = np.flatnonzero(reachable)
    sel = np.isin(fr.cluster, keep)
    kept = fr.keep(keep)
    cells, cl, c = fr.cells[sel], kept.cluster, costs[sel]
    order = np.lexsort((cells, c, cl))
    first = order[np.r_[0, np.flatnonzero(np.diff(cl[order])) + 1]] if order.size else order
    return Survey(known, pose, kept, dist, c[first], cells[first])


def ref_unknown_within(known: np.ndarray, cells: np.ndarray, radius: int) -> np.ndarray:
    """One disk-masked window count per cell."""
    unknown = np.pad(known == UNKNOWN, radius, constant_values=False)
    mask, side = disk(radius), 2 * radius + 1
    return np.array([np.count_nonzero(unknown[r: r + side, c: c + side] & mask) for r, c in cells], dtype=float)


def go_to(s: Survey, goal: Cell) -> Decision | None:
    path = extract_path(s.dist, s.known, goal)
    return None if len(path) == 0 else Decision((int(goal[0]), int(goal[1])), path, float(s.dist[goal]))


def ref_cost_function(obs: Observation) -> Decision | None:
    s = ref_survey(obs.known, obs.pose, 5)
    if len(s) == 0:
        return None
    goals = s.goals
    info = ref_unknown_within(obs.known, goals, 35)
    prox = visibility_loss(goals, list(obs.claimed.values()), 35)
    return go_to(s, tuple(goals[int(np.argmin(s.cluster_cost - 0.02 * info + 150.0 * prox))]))


def ref_coordinated(obs: Observation, beta: float = 1.0, sensor_range: float = 35) -> Decision | None:
    s = ref_survey(obs.known, obs.pose, 5)
    if len(s) == 0:
        return None
    targets = s.goals
    claimed = np.asarray(list(obs.claimed.values()), float).reshape(-1, 2)
    d = np.linalg.norm(targets[:, None, :] - claimed[None, :, :], axis=2)
    utility = 1.0 - np.clip(1.0 - d / sensor_range, 0.0, None).sum(axis=1)
    cost = s.cluster_cost / max(float(s.cluster_cost.max()), 1e-9)
    return go_to(s, tuple(targets[int(np.argmax(utility - beta * cost))]))


def ref_assignment(obs: Observation, w_claim: float = 300.0) -> Decision | None:
    from scipy.optimize import linear_sum_assignment

    s = ref_survey(obs.known, obs.pose, 5)
    if len(s) == 0:
        return None
    robots = sorted([obs.robot, *(v for v, p in obs.teammates.items() if obs.known[p] == FREE)])
    targets = s.goals
    cost = np.empty((len(robots), len(s)))
    for i, v in enumerate(robots):
        if v == obs.robot:
            path = s.cluster_cost
        else:
            d = distance_field(obs.known, obs.teammates[v]).ravel()[s.frontiers.cells]
            path = np.full(len(s), np.inf)
            np.minimum.at(path, s.frontiers.cluster, d)
        others = [g for u, g in obs.claimed.items() if u != v]
        cost[i] = path + w_claim * visibility_loss(targets, others, 35)
    rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, UNREACHABLE_COST))
    mine = cols[rows == robots.index(obs.robot)]
    best = int(mine[0]) if mine.size else int(np.argmin(s.cluster_cost))
    return go_to(s, cell_of(s.cluster_goal[best], obs.known.shape))


def ref_mmpf(obs: Observation) -> Decision | None:
    s = ref_survey(obs.known, obs.pose, 5)
    if len(s) == 0:
        return None
    known = obs.known
    u = np.zeros(known.shape)
    for f in np.argsort(s.cluster_cost, kind="stable")[:8]:
        rep = tuple(s.frontiers.representatives[f])
        source = rep if np.isfinite(s.dist[rep]) else cell_of(s.cluster_goal[f], known.shape)
        u -= 1.0 * s.frontiers.sizes[f] / (distance_field(known, source) + 1.0)
    for v in sorted(obs.teammates):
        if known[obs.teammates[v]] == FREE:
            u += 1.0 * np.maximum(0.0, 60.0 - distance_field(known, obs.teammates[v]))
    u[~np.isfinite(s.dist)] = np.inf
    stop = s.frontiers.mask.astype(np.uint8)
    out = np.zeros(2, dtype=np.int64)
    h, w = known.shape
    lib.fx_potential_descent(ptr(u), ptr(known), ptr(stop), h, w, obs.pose[0], obs.pose[1], 300, ptr(out))
    r, c = int(out[0]), int(out[1])
    if not stop[r, c] or (r, c) == tuple(obs.pose):
        return go_to(s, cell_of(s.cluster_goal[int(np.argmin(s.cluster_cost))], known.shape))
    return go_to(s, (r, c))


def ref_learned(name: str):
    pol = make_policy(name)

    def decide(obs: Observation) -> Decision | None:
        s = ref_survey(obs.known, obs.pose, 5)
        action = float(pol.actor(observation_vector(obs.known, obs.pose, pol.obs.size))[0])
        k = select_frontier(s, obs.pose, action, pol.direction_weight, pol.info_weight)
        return None if k is None else go_to(s, cell_of(int(s.cluster_goal[k]), obs.known.shape))

    return decide


REFERENCES = {"cost_function": ref_cost_function, "coordinated": ref_coordinated,
              "coordinated_assignment": ref_assignment, "mmpf": ref_mmpf}


def random_map(rng: np.random.Generator) -> tuple[np.ndarray, Cell]:
    h, w = (int(v) for v in rng.integers(4, 50, 2))
    p = rng.dirichlet([4, 1, 1])
    known = rng.choice(np.array([0, 1, 2], dtype=np.uint8), size=(h, w), p=p).astype(np.uint8)
    free = np.argwhere(known == FREE)
    if len(free) == 0:
        known[0, 0] = FREE
        free = np.array([[0, 0]])
    r, c = free[rng.integers(len(free))]
    return known, (int(r), int(c))


def observations() -> list[Observation]:
    """Every robot's observation, with teammates and claims, at several stages of office explorations."""
    truth = load_map("office")
    out = []
    for seed, n in [(0, 3), (1, 2)]:
        for coverage in (0.15, 0.45, 0.75, 0.95):
            world = World(truth, random_starts(truth, n, np.random.default_rng(seed)))
            ex = Explorer(world, [make_policy("greedy") for _ in range(n)], ExploreConfig(target_coverage=coverage))
            ex.run()
            for u in range(n):
                mates = {v: world.poses[v] for v in range(n) if v != u}
                claimed = {v: ex.brains[v].goal for v in mates if ex.brains[v].goal is not None}
                out.append(Observation(u, world.poses[u], world.local_map(u), mates, claimed))
    return out


def random_observations(n: int = 60) -> list[Observation]:
    """Random maps (small clusters, walled-off pockets) with a teammate and a claimed goal."""
    rng = np.random.default_rng(11)
    out = []
    for _ in range(n):
        known, pose = random_map(rng)
        free = np.argwhere(known == FREE)
        mate = tuple(int(v) for v in free[rng.integers(len(free))])
        goal = (int(rng.integers(known.shape[0])), int(rng.integers(known.shape[1])))
        out.append(Observation(0, pose, known, {1: mate}, {1: goal}))
    return out


OBSERVATIONS = observations() + random_observations()


def same(a: Decision | None, b: Decision | None) -> bool:
    if a is None or b is None:
        return a is b
    return a.goal == b.goal and a.cost == b.cost and np.array_equal(a.path, b.path)


@pytest.mark.parametrize("min_size", [1, 3, 6])
def test_survey_matches_the_whole_map_survey(min_size: int) -> None:
    rng = np.random.default_rng(min_size)
    for _ in range(150):
        known, pose = random_map(rng)
        a, b = ref_survey(known, pose, min_size), survey(known, pose, min_size)
        for f in ("cells", "cluster", "sizes", "centroids", "representatives"):
            x, y = getattr(a.frontiers, f), getattr(b.frontiers, f)
            assert x.dtype == y.dtype and np.array_equal(x, y), f
        for f in ("dist", "cluster_cost", "cluster_goal"):
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == y.dtype and np.array_equal(x, y), f
        rows, cols = np.unravel_index(a.cluster_goal, known.shape)
        assert np.array_equal(b.goals, np.stack([rows, cols], axis=1)) and b.goals is b.goals


def test_surveyor_within_is_the_full_survey_cut_at_the_radius() -> None:
    rng = np.random.default_rng(7)
    for _ in range(100):
        known, pose = random_map(rng)
        full = ref_survey(known, pose, 1)
        radius = float(rng.uniform(0, 40))
        with Surveyor(known, pose, 1) as sv:
            s = sv.within(radius)
            complete = sv.complete
        if len(full) and not complete and full.frontiers.sizes.max() >= 1:
            inside = np.flatnonzero(full.cluster_cost <= radius)
            assert np.array_equal(s.cluster_cost, full.cluster_cost[inside])
            assert np.array_equal(s.cluster_goal, full.cluster_goal[inside])
            assert np.array_equal(s.frontiers.sizes, full.frontiers.sizes[inside])


def test_search_costs_match_the_distance_field() -> None:
    rng = np.random.default_rng(3)
    for _ in range(100):
        known, pose = random_map(rng)
        ref = distance_field(known, pose)
        with Search(known, pose) as s:
            cells = np.argwhere(known == FREE)[:20]
            assert all(s.cost(tuple(c)) == ref[tuple(c)] for c in cells)
            s.run()
            assert np.array_equal(s.field(), ref)


def test_unknown_within_matches_the_window_count() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        h, w = (int(v) for v in rng.integers(1, 80, 2))
        known = rng.integers(0, 3, (h, w)).astype(np.uint8)
        cells = np.stack([rng.integers(0, h, 6), rng.integers(0, w, 6)], axis=1)
        radius = int(rng.integers(0, 40))
        a, b = ref_unknown_within(known, cells, radius), unknown_within(known, cells, radius)
        assert a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("name", sorted(REFERENCES) + ["maddpg", "ddpg"])
def test_decisions_match_the_reference(name: str) -> None:
    ref = REFERENCES[name] if name in REFERENCES else ref_learned(name)
    pol = make_policy(name, untuned=True)  # the references hold the constructors' defaults
    for obs in OBSERVATIONS:
        assert same(pol.decide(obs), ref(obs)), (obs.robot, obs.pose)


def ref_nearest(known: np.ndarray, pose: Cell, min_size: int, k: int) -> Survey:
    """:meth:`Surveyor.nearest` by its definition: the full survey cut at the k-th nearest cluster of
    ``min_size`` cells (the whole survey when k = 0 or fewer are reachable)."""
    full = ref_survey(known, pose, min_size)
    big = np.sort(full.cluster_cost[full.frontiers.sizes >= min_size])
    if k == 0 or big.size < k:
        return full
    inside = np.flatnonzero(full.cluster_cost <= big[k - 1])
    return Survey(known, pose, full.frontiers.keep(inside), None, full.cluster_cost[inside],
                  full.cluster_goal[inside])


@pytest.mark.parametrize("k", [0, 1, 2, 3, 12])
def test_surveyor_nearest_is_the_full_survey_cut_at_the_kth_cluster(k: int) -> None:
    """Counting the map's large clusters first (to stop once all are reached) changes no survey."""
    rng = np.random.default_rng(20 + k)
    cases = [random_map(rng) for _ in range(150)] + [(o.known, o.pose) for o in OBSERVATIONS[:16]]
    for known, pose in cases:
        a = ref_nearest(known, pose, 5, k)
        with Surveyor(known, pose, 5) as sv:
            b = sv.nearest(k)
        for f in ("cells", "cluster", "sizes", "centroids", "representatives"):
            assert np.array_equal(getattr(a.frontiers, f), getattr(b.frontiers, f)), f
        assert np.array_equal(a.cluster_cost, b.cluster_cost) and np.array_equal(a.cluster_goal, b.cluster_goal)


def test_big_cluster_count_matches_the_whole_map_frontiers() -> None:
    rng = np.random.default_rng(9)
    for _ in range(300):
        known, _ = random_map(rng)
        min_size = int(rng.integers(0, 8))
        assert count_big_clusters(known, min_size) == int(np.sum(detect_frontiers(known).sizes >= min_size))


def ref_block_counts(known: np.ndarray, size: int) -> np.ndarray:
    """Cells of each state per block, by reshaping a padded copy (the definition of :func:`block_counts`)."""
    h, w = known.shape
    bh, bw = -(-h // size), -(-w // size)
    padded = np.full((bh * size, bw * size), 3, dtype=np.uint8)
    padded[:h, :w] = known
    blocks = padded.reshape(size, bh, size, bw)
    return np.stack([(blocks == s).sum(axis=(1, 3)) for s in range(3)]).astype(np.int32)


def test_block_counts_match_the_reshaped_count() -> None:
    rng = np.random.default_rng(4)
    shapes = [(int(h), int(w)) for h, w in rng.integers(1, 200, (150, 2))] + [(3, 5000), (70000, 2)]
    for h, w in shapes:
        known = rng.integers(0, 4, (h, w)).astype(np.uint8)  # 3: the padding state, counted as none
        size = int(rng.integers(1, min(h, 40) + 1))
        assert np.array_equal(block_counts(known, size)[0], ref_block_counts(known, size)), (h, w, size)


@pytest.mark.parametrize("beta,sensor_range", [(0.0, 35), (0.4, 35), (1.63, 69), (6.0, 20), (-1.0, 35)])
def test_coordinated_stops_early_only_when_the_winner_is_certain(beta: float, sensor_range: int) -> None:
    """The search that stops once no farther cluster can win gives the full survey's choice, for any beta."""
    pol = make_policy("coordinated", beta=beta, sensor_range=sensor_range)
    for obs in OBSERVATIONS:
        assert same(pol.decide(obs), ref_coordinated(obs, beta, sensor_range)), (obs.robot, obs.pose)


@pytest.mark.parametrize("w_claim", [0.0, 40.0, 300.0, 5000.0])
def test_assignment_with_one_teammate_grows_its_search_only_until_the_pair_is_certain(w_claim: float) -> None:
    """Two robots: the teammate's search stops once the cheapest pair is certain; the same goals as the
    assignment over every cluster's cost (ties and near ties fall back to it)."""
    pol = make_policy("coordinated_assignment", w_claim=w_claim, sensor_range=35)
    for obs in OBSERVATIONS:
        assert same(pol.decide(obs), ref_assignment(obs, w_claim)), (obs.robot, obs.pose)


def test_an_extended_search_is_a_fresh_search_on_the_grown_map() -> None:
    """Searches kept across decisions (MMPF's) repaired after unknown cells turn free: same values,
    and every cell below the farthest settled one settled, before and after running on."""
    rng = np.random.default_rng(13)
    for _ in range(400):
        known, pose = random_map(rng)
        search = Search(known, pose)
        try:
            for _ in range(4):
                free = np.argwhere(known == FREE)
                how = int(rng.integers(3))
                if how == 0:
                    search.run(float(rng.uniform(0, 30)))
                elif how == 1:
                    search.run()
                else:
                    search.run(until=tuple(int(v) for v in free[rng.integers(len(free))]))
                grown = known.copy()
                unknown = np.flatnonzero(grown.ravel() == UNKNOWN)
                if unknown.size == 0:
                    break
                turned = rng.choice(unknown, size=min(unknown.size, int(rng.integers(1, 20))), replace=False)
                grown.ravel()[turned] = rng.choice(np.array([0, 0, 1], dtype=np.uint8), size=turned.size)
                search.extend(grown, np.flatnonzero((known != FREE) & (grown == FREE)).astype(np.int32))
                known = grown
                ref, got = distance_field(known, pose), search.field()
                settled = np.isfinite(got)
                assert np.array_equal(got[settled], ref[settled])
                assert not settled.any() or not np.any(ref[~settled] < got[settled].max())
        finally:
            search.close()


@pytest.mark.parametrize(("n", "coverage"), [(2, 0.35), (3, 0.6)])
def test_mmpf_keeping_its_searches_decides_as_the_reference_all_along(n: int, coverage: float) -> None:
    """Every decision of an MMPF exploration of office, its searches kept from one decision to the
    next while the map grows, is the whole-map reference's."""
    truth = load_map("office")
    world = World(truth, random_starts(truth, n, np.random.default_rng(n)))
    policies = [make_policy("mmpf", untuned=True) for _ in range(n)]
    checked = []
    for pol in policies:
        decide = pol.decide

        def compare(obs: Observation, decide=decide) -> Decision | None:
            got = decide(obs)
            assert same(got, ref_mmpf(obs)), (obs.robot, obs.pose)
            checked.append(obs.robot)
            return got

        pol.decide = compare
    Explorer(world, policies, ExploreConfig(target_coverage=coverage)).run()
    assert len(checked) > 50
