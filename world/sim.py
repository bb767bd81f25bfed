"""The world simulator: ground truth, robot poses, sensing, local and fused maps.

The world moves robots one 8-connected cell at a time (it refuses any other move),
senses at every cell a robot enters, keeps each robot's local map, and fuses the
maps every ``fusion_period`` steps (1 = every step, as in the paper). It decides
nothing: choosing goals and paths is the job of ``agents``.

Degraded links (off by default): with ``comm_range`` > 0, robots exchange maps only
with robots within that many cells (straight-line distance), directly or through
a chain of robots in range; with ``drop_rate`` > 0, each robot's link fails for a
whole fusion round with that probability (drawn from ``link_seed``, the step and
the robot id: the same seed gives the same outages). Each group of linked robots
merges its members' local maps; what a robot missed reaches it when it is linked
again. The fused map (what anyone knows: coverage, D90/D98) is unaffected.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from world._native import address, lib
from world.grid import SQRT2, UNKNOWN, Cell, step_length
from world.maps import GroundTruth, check_starts
from world.metrics import MetricsTracker
from world.sensor import DEFAULT_RANGE, Sensor


@dataclass(frozen=True)
class WorldConfig:
    """Physical settings of a run."""

    sensor_range: int = DEFAULT_RANGE
    fusion_period: int = 1  # steps between map fusions; 0 never fuses
    comm_range: float = 0.0  # cells; robots farther apart do not exchange maps (0: unlimited)
    drop_rate: float = 0.0  # probability that a robot's link fails for one fusion round
    link_seed: int = 0

    @property
    def degraded(self) -> bool:
        return self.comm_range > 0 or self.drop_rate > 0


class InvalidMove(ValueError):
    """A robot was asked to move somewhere it cannot go in one step."""


class Sensed(NamedTuple):
    """What one robot's move and sensing gave: cells its map gained, new to its own observations, new to anyone."""

    gained: int
    own: int
    anyone: int


@dataclass
class Walk:
    """What :meth:`World.walk` did: the steps taken, and per robot the cells it revealed first (``gain``), those
    new to it that someone had already seen (``seen_again``), and whether its path was refused (``rejected``)."""

    steps: int
    gain: list[int]
    seen_again: list[int]
    rejected: list[int]

    @staticmethod
    def empty(n: int) -> Walk:
        return Walk(0, [0] * n, [0] * n, [0] * n)


class _Buffers:
    """Raw addresses of what the moving, sensing and fusing kernels read and write, and their scratch.

    Taking an address costs about 2 us, as much as a small scan, so they are taken once and kept while
    the world's maps, map versions and the metrics' masks stay the same objects (:meth:`World.add_robot`
    and :meth:`World.restore` replace them; a copied world drops its buffers, see ``World.__getstate__``).
    """

    def __init__(self, world: World) -> None:
        self.arrays = (world.local, world.fused, world.map_version, *world.metrics.masks())
        local, fused, version, mine, anyone = self.arrays
        n, cells = world.n, world.shape[0] * world.shape[1]
        if (local.shape != (n, *world.shape) or fused.shape != world.shape or version.shape != (n,)
                or mine.shape != (n, cells) or anyone.shape != (cells,)):
            raise ValueError("the world's maps and metrics masks do not match its robots and map")
        local_at, mine_at, anyone_at = address(np.uint8, local), address(np.bool_, mine), address(np.bool_, anyone)
        self.robot = [(local_at + v * cells, mine_at + v * cells, anyone_at) for v in range(n)]
        self.moves = np.zeros((n, 4), dtype=np.int64)  # per robot: from row, col, to row, col
        self.has = np.zeros(n, dtype=np.uint8)
        self.out = np.empty((n, world.scanner.n_cells), dtype=np.int64)
        self.n_new = np.zeros(n, dtype=np.int64)
        self.counts = np.zeros((n, 2), dtype=np.int64)
        self.status = np.zeros(n, dtype=np.uint8)
        free_at, truth_at, fused_at = address(np.bool_, world._free), address(np.uint8, world._truth_flat), \
            address(np.uint8, fused)
        version_at = address(np.int64, version)
        self.move_args = (free_at, *world.shape, n, self.moves.ctypes.data, self.has.ctypes.data,
                          local_at, mine_at, anyone_at, self.out.ctypes.data, self.n_new.ctypes.data,
                          self.counts.ctypes.data, self.status.ctypes.data)
        # sc_fuse's arguments after the cells: truth, fused, local maps, their count and size, UNKNOWN, versions.
        self.fuse_args = (truth_at, fused_at, local_at, n, cells, UNKNOWN, version_at)
        # sc_walk's map arguments: free mask; local maps, own and anyone's flags; truth, fused map.
        self.walk_maps = (free_at, local_at, mine_at, anyone_at, truth_at, fused_at)
        self.version_at = version_at
        self.grow_fusing(n * world.scanner.n_cells)

    def grow_fusing(self, size: int) -> None:
        """Room for ``size`` cells waiting to be fused (one scan per robot fits from the start)."""
        self.fusing = np.empty(size, dtype=np.int64)
        self.fusing_at = self.fusing.ctypes.data

    def current(self, world: World) -> bool:
        """Whether these addresses still point into ``world``'s arrays."""
        local, fused, version, mine, anyone = self.arrays
        m_mine, m_anyone = world.metrics.masks()
        return (local is world.local and fused is world.fused and version is world.map_version and mine is m_mine
                and anyone is m_anyone)


class World:
    """Ground truth plus the state of every robot; advance it with :meth:`move` (or :meth:`move_all`) and
    :meth:`end_step`."""

    def __init__(self, truth: GroundTruth, starts: list[Cell], config: WorldConfig | None = None,
                 track_changes: bool = False) -> None:
        self.config = config or WorldConfig()
        if self.config.fusion_period < 0:
            raise ValueError("fusion_period must be >= 0")
        if not 0.0 <= self.config.drop_rate <= 1.0 or not self.config.comm_range >= 0:
            raise ValueError("drop_rate must be in [0, 1] and comm_range >= 0")
        check_starts(truth, starts)
        self.truth = truth
        self.n = len(starts)
        self.shape = truth.shape
        self._truth_flat = truth.cells.ravel()
        self._free = np.ascontiguousarray(truth.free, dtype=np.bool_)  # the move kernel reads it flat
        self.scanner = Sensor.shared(self.config.sensor_range).bind(truth.cells)
        self.local = np.full((self.n, *self.shape), UNKNOWN, dtype=np.uint8)
        self.fused = np.full(self.shape, UNKNOWN, dtype=np.uint8)
        self.poses: list[Cell] = [(int(r), int(c)) for r, c in starts]
        self.trails: list[list[Cell]] = [[p] for p in self.poses]
        self.alive = np.ones(self.n, dtype=bool)
        self.map_version = np.zeros(self.n, dtype=np.int64)  # bumped whenever a local map changes
        self.steps = 0
        self.metrics = MetricsTracker(self.n, truth.n_explorable, truth.cells.size, truth.resolution)
        self._pending: list[list[np.ndarray]] = [[] for _ in range(self.n)]
        # With track_changes, what each local map gained (own sensing, fusion) waits here
        # until drain_changes(): the fleet's world process sends it to the robot.
        self.track_changes = track_changes
        self._sensed_out: list[list[np.ndarray]] = [[] for _ in range(self.n)]
        self._fused_out: list[list[np.ndarray]] = [[] for _ in range(self.n)]
        self.groups = np.zeros(self.n, dtype=np.int64)  # link group of each robot at the last fusion
        self._buffers: _Buffers | None = None  # see _kernel_buffers
        # Whether every local map equalled the fused map after the last fusion (see maps_agree).
        self._agreed = True
        for u in range(self.n):
            self._sense(u)
        if self.config.fusion_period:
            self._fuse()
        self.metrics.record(self.steps)

    @property
    def coverage(self) -> float:
        return self.metrics.coverage

    def maps_agree(self) -> bool:
        """Whether every robot's local map equals the fused map now: so one encoding of it serves every robot.

        True between steps when maps fuse every step over perfect links: a fusion gives every local map
        all the cells sensed since the previous one, so maps that agreed then agree again, and they all
        started unknown. Degraded links end it for the run; a restored world is not trusted with it.
        """
        return self._agreed and not any(self._pending)

    def local_map(self, u: int) -> np.ndarray:
        """Robot ``u``'s own map (a view; do not modify)."""
        return self.local[u]

    def known_map(self) -> np.ndarray:
        """Everything any robot knows (the fused map when fusing every step)."""
        out = self.local[0].copy()
        for local in self.local[1:]:
            np.copyto(out, local, where=out == UNKNOWN)
        return out

    def move(self, u: int, cell: Cell) -> int:
        """Move robot ``u`` one cell, sense there, and return how many cells its map gained."""
        cell = (int(cell[0]), int(cell[1]))
        if not self.alive[u]:
            raise InvalidMove(f"robot {u} is not alive")
        targets: list[Cell | None] = [None] * self.n
        targets[u] = cell
        sensed = self.move_all(targets)[u]
        if sensed is None:
            raise InvalidMove(f"robot {u} cannot move from {self.poses[u]} to {cell} in one step")
        return sensed.gained

    def move_all(self, targets: Sequence[Cell | None]) -> list[Sensed | None]:
        """Move every robot ``u`` whose ``targets[u]`` is a cell there, in id order, as :meth:`move` one robot after
        the other would; per robot what it sensed, ``None`` where it had no target or the move was refused (not
        alive, or not one legal step: nothing raised, nothing changed). One kernel call checks, and senses for,
        every robot: the environments step several robots many times per decision."""
        n = self.n
        if len(targets) != n:
            raise ValueError(f"{len(targets)} targets for {n} robots")
        buf = self._kernel_buffers()
        for u, t in enumerate(targets):
            if t is None or not self.alive[u]:
                buf.has[u] = 0
                continue
            buf.has[u] = 1
            buf.moves[u] = (*self.poses[u], t[0], t[1])
        lib.sc_move_all(self.scanner._args, *buf.move_args)
        out: list[Sensed | None] = [None] * n
        m = self.metrics
        for u, (ok, k, (own, anyone)) in enumerate(zip(buf.status.tolist(), buf.n_new.tolist(), buf.counts.tolist(),
                                                      strict=True)):
            if not ok:
                continue
            cell = (int(targets[u][0]), int(targets[u][1]))
            m.add_distance(u, step_length(self.poses[u], cell))
            self.poses[u] = cell
            self.trails[u].append(cell)
            self._sensed(u, buf.out[u, :k].copy(), own, anyone)
            out[u] = Sensed(k, own, anyone)
        return out

    def end_step(self) -> None:
        """Close a step: fuse maps when due, record metrics."""
        self.steps += 1
        period = self.config.fusion_period
        if period and self.steps % period == 0:
            self._fuse()
        self.metrics.record(self.steps)

    def walk(self, paths: Sequence[np.ndarray | None], max_moves: int, target_coverage: float) -> Walk:
        """Every robot follows its path (``path[0]`` is where it stands), one cell a step, all robots a step at a
        time, as :meth:`move_all` and :meth:`end_step` in turn would; a move that is not one legal step (or a
        robot not alive) ends that robot's path there. Stops when no robot moved, after ``max_moves`` steps, or
        once the coverage reaches ``target_coverage``.

        Fusing every step over perfect links (what training runs), the whole walk is one kernel call: the
        environments' decisions walk about ten cells each, and a step's Python costs more than its sensing."""
        if self.config.fusion_period == 1 and not self.config.degraded and not self.track_changes \
                and not any(self._pending):
            return self._walk_kernel(paths, max_moves, target_coverage)
        return self._walk_steps(paths, max_moves, target_coverage)

    def _walk_steps(self, paths: Sequence[np.ndarray | None], max_moves: int, target_coverage: float) -> Walk:
        """:meth:`walk` one :meth:`move_all` and :meth:`end_step` at a time (any configuration)."""
        cells: list[list | None] = [None if p is None else np.asarray(p).tolist() for p in paths]
        walk = Walk.empty(self.n)
        index = [1] * self.n
        while walk.steps < max_moves:
            targets = [None if p is None or index[u] >= len(p) else p[index[u]] for u, p in enumerate(cells)]
            moved = False
            for u, sensed in enumerate(self.move_all(targets)):
                if targets[u] is None:
                    continue
                if sensed is None:
                    cells[u] = None
                    walk.rejected[u] += 1
                    continue
                index[u] += 1
                moved = True
                walk.gain[u] += sensed.anyone
                walk.seen_again[u] += sensed.own - sensed.anyone
            if not moved:
                break
            self.end_step()
            walk.steps += 1
            if self.coverage >= target_coverage:
                break
        return walk

    def _walk_kernel(self, paths: Sequence[np.ndarray | None], max_moves: int, target_coverage: float) -> Walk:
        """:meth:`walk` in one ``sc_walk`` call, then the poses, trails and coverage curve booked as
        :meth:`move_all` and :meth:`end_step` book them."""
        n, m, buf = self.n, self.metrics, self._kernel_buffers()
        lengths = [0 if p is None else len(p) for p in paths]
        flat = np.zeros((max(sum(lengths), 1), 2), dtype=np.int64)
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(lengths, out=offsets[1:])
        for u, p in enumerate(paths):
            if lengths[u]:
                flat[offsets[u]: offsets[u + 1]] = p
        poses = np.asarray(self.poses, dtype=np.int64)
        walked, rejected, gain, seen_again = (np.zeros(n, dtype=np.int64) for _ in range(4))
        known = np.array([m.known], dtype=np.int64)
        alive = self.alive.astype(np.uint8)
        rows = max(int(max_moves), 0)
        step_distance = np.empty((rows, n))
        step_known, step_observed, step_moves0 = (np.empty(rows, dtype=np.int64) for _ in range(3))
        free_at, *maps_at = buf.walk_maps
        steps = lib.sc_walk(self.scanner._args, free_at, *self.shape, n, flat.ctypes.data,
                            offsets.ctypes.data, alive.ctypes.data, rows, int(m.n_explorable),
                            float(target_coverage), SQRT2, *maps_at, buf.fusing_at, buf.version_at,
                            poses.ctypes.data, walked.ctypes.data, rejected.ctypes.data, gain.ctypes.data,
                            seen_again.ctypes.data, address(np.float64, m.distance), address(np.int64, m.moves),
                            address(np.int64, m.cells_observed), known.ctypes.data, step_distance.ctypes.data,
                            step_known.ctypes.data, step_observed.ctypes.data, step_moves0.ctypes.data)
        m.known = int(known[0])
        for u in range(n):
            if walked[u]:
                trail = flat[offsets[u] + 1: offsets[u] + 1 + walked[u]].tolist()
                self.trails[u].extend(map(tuple, trail))
                self.poses[u] = tuple(trail[-1])
        totals = step_distance[:steps].sum(axis=1).tolist()
        for t in range(steps):
            self.steps += 1
            m.record_point(self.steps, totals[t], int(step_known[t]), int(step_observed[t]), int(step_moves0[t]))
        return Walk(steps, gain.tolist(), seen_again.tolist(), rejected.tolist())

    def state(self) -> dict[str, np.ndarray]:
        """The world's state as plain arrays (for :meth:`restore`): maps, poses, trails, metrics.

        Taken between steps; cells sensed but not yet fused are included.
        """
        lengths = np.array([len(t) for t in self.trails], dtype=np.int64)
        pending = [np.concatenate(p) if p else np.zeros(0, np.int64) for p in self._pending]
        return {"local": self.local, "fused": self.fused, "poses": np.asarray(self.poses, dtype=np.int64),
                "trail_lengths": lengths, "trails": np.concatenate([np.asarray(t, np.int64) for t in self.trails]),
                "alive": self.alive, "map_version": self.map_version, "steps": np.array(self.steps),
                "pending_lengths": np.array([p.size for p in pending], np.int64),
                "pending": np.concatenate(pending) if pending else np.zeros(0, np.int64), **self.metrics.state()}

    @staticmethod
    def restore(truth: GroundTruth, a: dict[str, np.ndarray], config: WorldConfig | None = None,
                track_changes: bool = False) -> World:
        """A world that continues from :meth:`state`. With ``track_changes``, each robot is served its
        whole local map again on its first tick (a robot process may hold a different map by then)."""
        poses = [(int(r), int(c)) for r, c in a["poses"]]
        if a["local"].shape[1:] != truth.shape or a["fused"].shape != truth.shape:
            raise ValueError(f"saved maps of shape {a['fused'].shape} do not fit the map {truth.shape}")
        w = World(truth, poses[:1], config, track_changes)  # mid-run, two robots may share a cell
        w.n, w.poses = len(poses), poses
        w.local = a["local"].astype(np.uint8).copy()
        w.fused = a["fused"].astype(np.uint8).copy()
        cuts = np.cumsum(a["trail_lengths"])[:-1]
        w.trails = [[(int(r), int(c)) for r, c in t] for t in np.split(a["trails"], cuts)]
        w.alive = a["alive"].astype(bool).copy()
        w.map_version = a["map_version"].astype(np.int64).copy()
        w.steps = int(a["steps"])
        w._agreed = False  # the saved maps may come from anywhere
        w.groups = w.link_groups()
        w._pending = [[p] for p in np.split(a["pending"], np.cumsum(a["pending_lengths"])[:-1])]
        w.metrics.restore(a)
        w._sensed_out = [[] for _ in range(w.n)]
        w._fused_out = [[w._known_cells(u)] if track_changes else [] for u in range(w.n)]
        return w

    def flush(self) -> None:
        """Fuse what the robots sensed since the last fusion (at the end of a free-running run)."""
        if self.config.fusion_period:
            self._fuse()

    def remove(self, u: int) -> None:
        """Take robot ``u`` out of the run; its contributions to the maps stay."""
        self.alive[u] = False

    def revive(self, u: int) -> None:
        """Bring robot ``u`` back where it was (a rejoin after a partition); its map kept gaining from fusion.

        With ``track_changes`` its next changes are its whole local map: the changes drained into ticks that
        the partition lost never reached its process, whose map would otherwise keep frontiers here known.
        """
        self.alive[u] = True
        if self.track_changes:
            self._fused_out[u] = [self._known_cells(u)]

    def _known_cells(self, u: int) -> np.ndarray:
        """Flat indices of every known cell of robot ``u``'s map: its whole map as changes, for a process
        whose copy may lack any of it (a restored world, a rejoin)."""
        return np.flatnonzero(self.local[u].ravel() != UNKNOWN)

    def add_robot(self, start: Cell) -> int:
        """A robot joining the run at ``start``: it starts from the fused map, senses, and gets the next id."""
        check_starts(self.truth, [start])
        u = self.n
        self.n += 1
        self.local = np.concatenate([self.local, self.fused[None]], axis=0)
        self.poses.append((int(start[0]), int(start[1])))
        self.trails.append([self.poses[u]])
        self.alive = np.append(self.alive, True)
        self.map_version = np.append(self.map_version, 0)
        self.groups = np.append(self.groups, self.groups.max() + 1)  # linked from the next fusion on
        self.metrics.add_robot()
        for lst in (self._pending, self._sensed_out, self._fused_out):
            lst.append([])
        # The newcomer starts from the fused map: that is what it has learned so far.
        self._fused_out[u].append(np.flatnonzero(self.fused.ravel() != UNKNOWN))
        self._sense(u)
        return u

    def linked(self, u: int, v: int) -> bool:
        """Whether robots ``u`` and ``v`` could talk at the last fusion (always, without degraded links)."""
        return not self.config.degraded or bool(self.groups[u] == self.groups[v])

    def link_groups(self) -> np.ndarray:
        """Group id per robot for this fusion round: linked robots share one; dead or cut-off robots are alone."""
        cfg = self.config
        n = self.n
        up = self.alive.copy()
        if cfg.drop_rate > 0:
            up &= np.array([np.random.default_rng([cfg.link_seed, self.steps, u]).random() >= cfg.drop_rate
                            for u in range(n)], dtype=bool)
        pos = np.asarray(self.poses, dtype=float)
        near = np.ones((n, n), dtype=bool)
        if cfg.comm_range > 0:
            near = ((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1) <= cfg.comm_range**2
        near &= up[:, None] & up[None, :]
        np.fill_diagonal(near, True)
        from scipy.sparse.csgraph import connected_components  # here: only degraded links need it (0.2 s to import)

        _, groups = connected_components(near, directed=False)
        return groups.astype(np.int64)

    def drain_changes(self, u: int) -> tuple[np.ndarray, np.ndarray]:
        """Cells robot ``u``'s map gained since the last call: (own sensing, fusion), flat indices."""
        out = []
        for lst in (self._sensed_out, self._fused_out):
            out.append(np.concatenate(lst[u]) if lst[u] else np.zeros(0, dtype=np.int64))
            lst[u] = []
        return out[0], out[1]

    def __getstate__(self) -> dict:
        """A copy or pickle of the world drops the kernels' buffers: their addresses point into this world's arrays."""
        return {**self.__dict__, "_buffers": None}

    def _kernel_buffers(self) -> _Buffers:
        """The kernels' buffers for the arrays the world holds now (made again after they were replaced)."""
        if self._buffers is None or not self._buffers.current(self):
            self._buffers = _Buffers(self)
        return self._buffers

    def _sense(self, u: int) -> int:
        """Robot ``u`` senses where it stands: its local map and the metrics learn what it sees."""
        new, own, anyone = self.scanner.sense(self.poses[u], *self._kernel_buffers().robot[u])
        self._sensed(u, new, own, anyone)
        return int(new.size)

    def _sensed(self, u: int, new: np.ndarray, own: int, anyone: int) -> None:
        """Book what robot ``u``'s sensing gave: the cells ``new`` to its map, and the metrics' counts."""
        self.metrics.credit(u, own, anyone)
        self._pending[u].append(new)
        if self.track_changes:
            self._sensed_out[u].append(new)
        self.map_version[u] += bool(new.size)

    def _fuse(self) -> None:
        """Share every robot's new cells with the fused map and with every local map."""
        batches = [b for pending in self._pending for b in pending]
        self._pending = [[] for _ in range(self.n)]
        if not self.config.degraded and not self.track_changes:
            self._fuse_all(batches)
            return
        new = np.concatenate(batches) if batches else np.zeros(0, dtype=np.int64)
        values = self._truth_flat[new]
        self.fused.reshape(-1)[new] = values
        if self.config.degraded:
            self._agreed = False
            self._fuse_groups()
            return
        if not new.size:
            return
        local = self.local.reshape(self.n, -1)
        gained = local[:, new] == UNKNOWN
        self.map_version += gained.any(axis=1)
        for u in range(self.n):
            self._fused_out[u].append(new[gained[u]])
        local[:, new] = values

    def _fuse_all(self, batches: list[np.ndarray]) -> None:
        """:meth:`_fuse` without degraded links or change tracking: one kernel pass over the new cells ``batches``
        (numpy's gathers and scatters over (robots, cells) and their temporaries cost several times more)."""
        size = sum(b.size for b in batches)
        if not size:
            return
        buf = self._kernel_buffers()
        if size > buf.fusing.size:
            buf.grow_fusing(size)
        np.concatenate(batches, out=buf.fusing[:size])
        lib.sc_fuse(buf.fusing_at, size, *buf.fuse_args)

    def _fuse_groups(self) -> None:
        """Degraded links: each group of linked robots merges its members' whole local maps."""
        self.groups = self.link_groups()
        local = self.local.reshape(self.n, -1)
        for g in np.unique(self.groups):
            members = np.flatnonzero(self.groups == g)
            if members.size < 2:
                continue
            # Known values agree with the truth and UNKNOWN (2) is the largest state: the
            # element-wise minimum is everything any member knows.
            merged = local[members].min(axis=0)
            for u in members:
                gained = np.flatnonzero(local[u] != merged)
                if gained.size:
                    local[u, gained] = merged[gained]
                    self.map_version[u] += 1
                    if self.track_changes:
                        self._fused_out[u].append(gained)
