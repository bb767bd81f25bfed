"""The fast environment step against the step-by-step path it replaced (issue 18).

``World.move_all`` checks, moves and senses every robot in one kernel call, sensing reveals and
counts in the same pass (``sc_sense``), fusion is one kernel pass (``sc_fuse``) and
``ExplorationEnv.advance`` indexes plain lists. The reference below is the code as it was: one
Python round per robot and cell (scan, reveal, observe), numpy fusion, the old ``advance`` loop.
Both must give the same poses, trails, maps, map versions, metrics, rewards, observations and
states, step by step, over whole episodes.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from agents.env import EnvConfig, ExplorationEnv
from agents.observation import encode_map
from world._native import reveal
from world.generate import generate_indoor
from world.grid import MOVES, UNKNOWN, Cell, is_valid_move, step_length
from world.maps import GroundTruth, load_map, random_starts
from world.sim import InvalidMove, World, WorldConfig

from .conftest import EXPLORE_BENCH, PAPER_STARTS


class ReferenceWorld(World):
    """The world as it stepped before the fast path: every move and scan its own Python round."""

    def move(self, u: int, cell: Cell) -> int:
        cell = (int(cell[0]), int(cell[1]))
        if not self.alive[u]:
            raise InvalidMove(f"robot {u} is not alive")
        if not is_valid_move(self._free, self.poses[u], cell):
            raise InvalidMove(f"robot {u} cannot move from {self.poses[u]} to {cell} in one step")
        self.metrics.add_distance(u, step_length(self.poses[u], cell))
        self.poses[u] = cell
        self.trails[u].append(cell)
        return self._sense(u)

    def _sense(self, u: int) -> int:
        flat, _ = self.scanner.scan(self.poses[u])
        new = reveal(flat, self._truth_flat, self.local[u].reshape(-1), UNKNOWN)
        self._pending[u].append(new)
        if self.track_changes:
            self._sensed_out[u].append(new)
        self.map_version[u] += bool(new.size)
        self.metrics.observe(u, flat)
        return int(new.size)

    def _fuse(self) -> None:
        batches = [b for pending in self._pending for b in pending]
        self._pending = [[] for _ in range(self.n)]
        new = np.concatenate(batches) if batches else np.zeros(0, dtype=np.int64)
        values = self._truth_flat[new]
        self.fused.reshape(-1)[new] = values
        if self.config.degraded:
            self._fuse_groups()
            return
        if not new.size:
            return
        local = self.local.reshape(self.n, -1)
        gained = local[:, new] == UNKNOWN
        self.map_version += gained.any(axis=1)
        if self.track_changes:
            for u in range(self.n):
                self._fused_out[u].append(new[gained[u]])
        local[:, new] = values


class ReferenceEnv(ExplorationEnv):
    """The environment on :class:`ReferenceWorld`, with ``advance`` and the encodings as they were."""

    def observe(self, u: int) -> np.ndarray:
        return self.obs_spec.encode(self.world.local_map(u), self.world.poses[u])

    def state(self) -> np.ndarray:
        w = self.world
        grid = encode_map(w.fused, w.poses, self.config.obs_size).ravel()
        locs = np.array([[r / max(w.shape[0] - 1, 1), c / max(w.shape[1] - 1, 1)] for r, c in w.poses],
                        dtype=np.float32).ravel()
        return np.concatenate([grid, locs])

    def reset(self, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed, options=options)
        w = self.world
        self.world = ReferenceWorld(w.truth, list(w.poses), w.config, w.track_changes)
        return self._observations(), {a: {} for a in self.agents}

    def advance(self, paths):
        w = self.world
        cfg = self.config
        paths = list(paths)
        rejected = np.zeros(w.n, dtype=int)
        known_before = w.metrics.known
        gain = np.zeros(w.n)
        seen_again = np.zeros(w.n)
        dist0 = w.metrics.distance.copy()
        moves = 0
        index = [1] * w.n
        while moves < cfg.max_moves:
            moved = False
            for u in range(w.n):
                p = paths[u]
                if p is None or index[u] >= len(p):
                    continue
                known0, own0 = w.metrics.known, int(w.metrics.cells_observed[u])
                try:
                    w.move(u, (int(p[index[u]][0]), int(p[index[u]][1])))
                except InvalidMove:
                    paths[u] = None
                    rejected[u] += 1
                    continue
                index[u] += 1
                moved = True
                new_any = w.metrics.known - known0
                gain[u] += new_any
                seen_again[u] += int(w.metrics.cells_observed[u]) - own0 - new_any
            if not moved:
                break
            w.end_step()
            moves += 1
            if w.coverage >= cfg.target_coverage:
                break
        self.steps += 1
        d = np.maximum(w.metrics.distance - dist0, 1.0)
        rewards = gain / d - cfg.penalty * seen_again / d
        done = w.coverage >= cfg.target_coverage or w.metrics.known == known_before and moves == 0
        truncated = self.steps >= cfg.max_steps
        obs = self._observations()
        infos = {a: {"gain": float(gain[u]), "distance": float(d[u]), "coverage": w.coverage,
                     "rejected": int(rejected[u])}
                 for u, a in enumerate(self.possible_agents)}
        terms = {a: bool(done) for a in self.possible_agents}
        truncs = {a: bool(truncated and not done) for a in self.possible_agents}
        rews = {a: float(rewards[u]) for u, a in enumerate(self.possible_agents)}
        if done or truncated:
            self.agents = []
        return obs, rews, terms, truncs, infos


def assert_same_world(a: World, b: World) -> None:
    """Every observable part of two worlds is equal: poses, trails, maps, versions, metrics and their masks."""
    assert a.poses == b.poses and a.trails == b.trails and a.steps == b.steps
    np.testing.assert_array_equal(a.local, b.local)
    np.testing.assert_array_equal(a.fused, b.fused)
    np.testing.assert_array_equal(a.map_version, b.map_version)
    np.testing.assert_array_equal(a.groups, b.groups)
    assert a.metrics.summary() == b.metrics.summary()
    assert a.metrics.curve == b.metrics.curve and a.metrics.reached == b.metrics.reached
    sa, sb = a.state(), b.state()
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def run_episodes(env: ExplorationEnv, episodes: int, seed: int, check: list | None = None) -> list:
    """Whole episodes under seeded random actions; every step's results and the world after it."""
    rng = np.random.default_rng(seed)
    log = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed * 100 + e)
        log.append(("reset", obs, env.state(), copy.deepcopy(env.world)))
        while env.agents:
            actions = {a: rng.uniform(-np.pi, np.pi, 1).astype(np.float32) for a in env.possible_agents}
            out = env.step(actions)
            log.append(("step", *out, env.state(), copy.deepcopy(env.world)))
    return log


def assert_same_logs(fast: list, ref: list) -> None:
    assert len(fast) == len(ref)
    for i, (f, r) in enumerate(zip(fast, ref, strict=True)):
        assert f[0] == r[0], i
        for x, y in zip(f[1:-1], r[1:-1], strict=True):
            if isinstance(x, dict):
                assert x.keys() == y.keys(), i
                for k in x:
                    np.testing.assert_array_equal(x[k], y[k], err_msg=f"entry {i}, {k}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"entry {i}")
        assert_same_world(f[-1], r[-1])


def env_live(log: list) -> bool:
    """Whether the last step logged left its episode running (neither terminated nor truncated)."""
    _, _, _, terms, truncs, *_ = log[-1]
    return not (any(terms.values()) or any(truncs.values()))


def _map(name: str) -> GroundTruth:
    if name == "room":
        path = EXPLORE_BENCH / "room.yaml"
        if not path.exists():
            pytest.skip(f"Explore-Bench maps not found at {EXPLORE_BENCH}")
        return load_map(path)
    if name == "office":
        return load_map("office")
    return GroundTruth(generate_indoor(120, 160, 5), 0.1, "generated5")


@pytest.mark.parametrize(("name", "n_robots", "seed"), [
    ("room", 2, 0), ("office", 4, 3), ("generated", 2, 4),
    pytest.param("room", 4, 1, marks=pytest.mark.slow), pytest.param("office", 2, 2, marks=pytest.mark.slow),
    pytest.param("generated", 4, 5, marks=pytest.mark.slow)])
def test_fast_step_equals_the_step_by_step_path(name: str, n_robots: int, seed: int) -> None:
    truth = _map(name)
    starts = tuple(PAPER_STARTS) if name == "room" and n_robots == 2 else None
    cfg = EnvConfig(n_robots=n_robots, starts=starts)
    fast = run_episodes(ExplorationEnv([truth], cfg, seed=seed), 2, seed)
    ref = run_episodes(ReferenceEnv([truth], cfg, seed=seed), 2, seed)
    assert_same_logs(fast, ref)
    assert sum(f[0] == "reset" for f in fast) == 2 and not env_live(fast)  # two whole episodes, each to its end


@pytest.mark.parametrize("setting", [
    {}, {"fusion_period": 3}, {"fusion_period": 0}, {"comm_range": 30.0}, {"drop_rate": 0.3, "link_seed": 4},
    {"track": True}, {"track": True, "comm_range": 25.0}, {"sensor_range": 9}])
def test_world_moves_equal_the_step_by_step_path(setting: dict) -> None:
    """Random walks with refused moves, a robot that dies and one that joins, every fusion and link setting,
    change tracking, a copy and a restored world: the fast world and the reference one stay equal."""
    setting = dict(setting)
    track = setting.pop("track", False)
    truth = GroundTruth(generate_indoor(100, 120, 11), 0.1, "generated11")
    cfg = WorldConfig(**setting)
    starts = random_starts(truth, 3, np.random.default_rng(1))
    worlds = [World(truth, starts, cfg, track), ReferenceWorld(truth, starts, cfg, track)]
    rng = np.random.default_rng(2)
    refused = agreed = 0
    for step in range(160):
        if step == 40:
            for w in worlds:
                w.remove(1)
        if step == 70:
            join = random_starts(truth, 1, np.random.default_rng(3))[0]
            assert [w.add_robot(join) for w in worlds] == [3, 3]
        if step == 100:  # a copy carries on as its original would (its kernels must not write into the original)
            worlds = [copy.deepcopy(worlds[0]), worlds[1]]
        if step == 130:
            worlds = [World.restore(truth, worlds[0].state(), cfg, track), worlds[1]]
            worlds[1] = World.restore(truth, worlds[1].state(), cfg, track)
            worlds[1].__class__ = ReferenceWorld  # restore() makes a World; the reference carries on as itself
        # Mostly legal moves, some illegal ones (a wall, a jump of two cells, the robot's own cell).
        moves = rng.integers(0, len(MOVES), worlds[0].n)
        jump = rng.random(worlds[0].n) < 0.1
        targets = [(r + int(MOVES[k][0]) * (2 if j else 1), c + int(MOVES[k][1]) * (2 if j else 1))
                   for (r, c), k, j in zip(worlds[0].poses, moves, jump, strict=True)]
        if step % 7 == 0:
            targets[0] = worlds[0].poses[0]
        results = []
        for w in worlds:
            got = []
            for u, t in enumerate(targets):
                try:
                    got.append(w.move(u, t))
                except InvalidMove:
                    got.append(None)
            results.append(got)
            w.end_step()
        assert results[0] == results[1], step
        refused += results[0].count(None)
        agree = all(np.array_equal(m, worlds[0].fused) for m in worlds[0].local) and not any(worlds[0]._pending)
        assert not worlds[0].maps_agree() or agree, step  # when it says so, every local map is the fused one
        agreed += worlds[0].maps_agree()
        assert_same_world(*worlds)
        if track:
            for u in range(worlds[0].n):
                for x, y in zip(worlds[0].drain_changes(u), worlds[1].drain_changes(u), strict=True):
                    np.testing.assert_array_equal(x, y)
    for w in worlds:
        w.flush()
    assert_same_world(*worlds)
    assert refused > 60 and worlds[0].n == 4  # the dead robot's moves, the jumps and walls were all refused
    # Over perfect links the maps agree after every fusion until the restore (steps 0-129), never otherwise.
    assert agreed == (130 // cfg.fusion_period if cfg.fusion_period and not cfg.degraded else 0)


def test_move_all_equals_moves_one_by_one() -> None:
    """``move_all`` (one kernel call for every robot) gives what :meth:`World.move` per robot in id order gives,
    refusals included, on robots that see the same cells (the order decides who explored a cell first)."""
    truth = GroundTruth(generate_indoor(100, 100, 12), 0.1, "generated12")
    free = np.argwhere(truth.free)
    starts = [tuple(int(v) for v in free[len(free) // 2 + k]) for k in (0, 1, 2)]
    one, batch = World(truth, starts), World(truth, starts)
    rng = np.random.default_rng(5)
    for _ in range(120):
        targets = [None if rng.random() < 0.2 else (r + int(MOVES[k][0]), c + int(MOVES[k][1]))
                   for (r, c), k in zip(one.poses, rng.integers(0, 8, 3), strict=True)]
        expected = []
        for u, t in enumerate(targets):
            known, own = one.metrics.known, int(one.metrics.cells_observed[u])
            try:
                gained = None if t is None else one.move(u, t)
            except InvalidMove:
                gained = None
            expected.append(None if gained is None else
                            (gained, int(one.metrics.cells_observed[u]) - own, one.metrics.known - known))
        got = batch.move_all(targets)
        assert [None if s is None else tuple(s) for s in got] == expected
        one.end_step()
        batch.end_step()
        assert_same_world(one, batch)


def test_walk_kernel_equals_the_step_by_step_walk() -> None:
    """``World.walk`` in one kernel call (fusion every step, perfect links) gives what ``move_all`` and
    ``end_step`` one step at a time give: paths of every length, refused moves (a wall, a jump, a robot that
    is not alive), robots without a path, the step limit and the coverage target."""
    truth = GroundTruth(generate_indoor(100, 120, 13), 0.1, "generated13")
    starts = random_starts(truth, 3, np.random.default_rng(7))
    kernel, steps = World(truth, starts), World(truth, starts)
    rng = np.random.default_rng(8)
    refused = stopped_at_target = 0
    for walk_no in range(80):
        if walk_no == 30:
            for w in (kernel, steps):
                w.remove(2)
        paths = []
        for r, c in kernel.poses:
            if rng.random() < 0.15:
                paths.append(None)
                continue
            cells = [(r, c)]
            for k in rng.integers(0, len(MOVES), int(rng.integers(0, 14))):
                jump = 2 if rng.random() < 0.03 else 1
                cells.append((cells[-1][0] + int(MOVES[k][0]) * jump, cells[-1][1] + int(MOVES[k][1]) * jump))
            paths.append(np.array(cells, dtype=np.int64))
        max_moves = int(rng.integers(1, 12))
        target = 1.0 if walk_no < 60 else kernel.coverage + 0.002  # late walks stop at the coverage target
        a = kernel.walk(paths, max_moves, target)
        b = steps._walk_steps(paths, max_moves, target)
        assert a == b, walk_no
        assert_same_world(kernel, steps)
        refused += sum(a.rejected)
        stopped_at_target += target < 1.0 and a.steps < max_moves and kernel.coverage >= target
    assert refused > 20 and stopped_at_target > 0


def test_bench_env_step_measures_real_steps() -> None:
    """``scripts/bench_env_step.py`` steps real environments in a fresh process and prints its table."""
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "scripts" / "bench_env_step.py"
    p = subprocess.run([sys.executable, str(script), "--map", "office", "--envs", "2", "--steps", "5", "--repeats",
                        "1"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    row = p.stdout.strip().splitlines()[-1].split("|")
    assert row[1].strip() == "this checkout" and float(row[2]) > 0 and float(row[3]) == float(row[2])


def test_a_revived_robot_is_served_its_whole_local_map() -> None:
    """Ticks lost in a partition took their drained changes with them: a rejoin serves the whole map again."""
    truth = GroundTruth(generate_indoor(100, 100, 3), 0.1, "revive")
    w = World(truth, random_starts(truth, 2, np.random.default_rng(0)), track_changes=True)
    assert w.drain_changes(1)[0].size  # its first scan, delivered in a tick that never arrives
    w.remove(1)
    w.revive(1)
    sensed, fused = w.drain_changes(1)
    known = np.flatnonzero(w.local[1].ravel() != UNKNOWN)
    assert np.array_equal(np.union1d(sensed, fused), known)
