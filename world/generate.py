"""Seeded procedural generator of indoor ground-truth maps.

``generate_indoor`` builds an office-like floor plan: rooms, corridors, doors and
furniture clutter, as a ``uint8`` map of ``FREE`` / ``OCCUPIED`` cells (see
``world.grid``). It exists so experiments can run on as many distinct, reproducible
worlds as they need instead of a handful of hand-drawn maps.

How a map is built:

1. **Binary space partition.** The floor inside the outer wall is one open rectangle.
   A rectangle longer than ``max_room`` is cut in two across its longer side. A long
   rectangle (``>= corridor_span``) is cut by a *corridor* (wall, open strip, wall)
   with a door every ``door_spacing`` cells on each side; a shorter one is cut by a
   plain wall with one door. Corridors that end against another corridor open into
   it, so corridors form a network.
2. **Doors stay open.** Each rectangle remembers the doors on its four sides, and a
   later cut is never placed across one. Every cut therefore joins its two halves
   through at least one door, and by induction all floor is one connected region.
3. **Clutter.** Small rectangular furniture blobs are dropped inside rooms (never in
   corridors or just around doors). Any furniture group that walls off a pocket of
   floor is taken away again, until the free cells are a single 4-connected region.

Everything random comes from ``numpy.random.default_rng(seed)``, so the same
arguments always give the same array. The work is per room and per blob, never per
cell: a 2000 x 2000 map takes a fraction of a second.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from world.grid import FREE, OCCUPIED

MIN_SIDE = 100
MAX_SIDE = 2000

#: Cells around a door (on both sides of its wall) that clutter must leave clear.
DOOR_CLEARANCE = 3
#: A cut is kept at least this many cells away from the edge of any door it passes.
DOOR_MARGIN = 1


@dataclass
class _Rect:
    """An open rectangle of floor, ``[lo[axis], hi[axis])`` along each axis.

    Sides are numbered ``2 * axis + end``: 0 top, 1 bottom, 2 left, 3 right.
    ``doors[side]`` lists the ``(start, stop)`` intervals of doors in the wall on that
    side, measured along the side; ``corridor[side]`` says whether that wall is the
    wall of a corridor (so a new corridor ending there can open into it).
    """

    lo: tuple[int, int]
    hi: tuple[int, int]
    doors: tuple[list[tuple[int, int]], ...]
    corridor: tuple[bool, ...]

    def size(self, axis: int) -> int:
        """Length of the rectangle along ``axis``."""
        return self.hi[axis] - self.lo[axis]


def _box(axis: int, a_lo: int, a_hi: int, b_lo: int, b_hi: int) -> tuple[slice, slice]:
    """Index of the box ``[a_lo, a_hi)`` along ``axis`` and ``[b_lo, b_hi)`` along the other.

    Writing cuts in terms of "the cut axis" and "the other axis" lets one piece of
    code draw both horizontal and vertical walls. Negative bounds are clamped to 0.
    """
    a = slice(max(a_lo, 0), max(a_hi, 0))
    b = slice(max(b_lo, 0), max(b_hi, 0))
    return (a, b) if axis == 0 else (b, a)


class _Layout:
    """Walls, doors and corridors of one map, built by recursive splitting."""

    def __init__(
        self,
        shape: tuple[int, int],
        rng: np.random.Generator,
        *,
        min_room: int,
        max_room: int,
        wall: int,
        door_width: int,
        corridor_width: int,
        corridor_span: int,
        door_spacing: int,
    ) -> None:
        self.rng = rng
        self.min_room = min_room
        self.max_room = max_room
        self.wall = wall
        self.door_width = door_width
        self.corridor_width = corridor_width
        self.corridor_span = corridor_span
        self.door_spacing = door_spacing
        self.grid = np.full(shape, FREE, dtype=np.uint8)
        #: Corridors and door surroundings: floor where clutter may not go.
        self.keepout = np.zeros(shape, dtype=bool)

    def build(self) -> None:
        """Draw the outer wall, then split the floor until every room is small enough."""
        h, w = self.grid.shape
        t = self.wall
        self.grid[:t, :] = OCCUPIED
        self.grid[-t:, :] = OCCUPIED
        self.grid[:, :t] = OCCUPIED
        self.grid[:, -t:] = OCCUPIED
        root = _Rect((t, t), (h - t, w - t), ([], [], [], []), (False,) * 4)
        stack = [root]  # depth-first with an explicit stack: deterministic order, no recursion limit
        while stack:
            stack.extend(self._split(stack.pop()))

    def _split(self, rect: _Rect) -> list[_Rect]:
        """Cut ``rect`` in two (returning the halves), or return ``[]`` if it is a room."""
        sizes = (rect.size(0), rect.size(1))
        if max(sizes) <= self.max_room:
            return []
        # Split the longer dimension (a coin flip for squares); fall back to the other one.
        first = int(self.rng.integers(2)) if sizes[0] == sizes[1] else int(np.argmax(sizes))
        for axis in (first, 1 - first):
            kinds = [True, False] if sizes[axis] >= self.corridor_span else [False]
            for corridor in kinds:
                thickness = 2 * self.wall + self.corridor_width if corridor else self.wall
                cut = self._pick_cut(rect, axis, thickness)
                if cut is not None:
                    return self._cut(rect, axis, cut, corridor)
        return []

    def _pick_cut(self, rect: _Rect, axis: int, thickness: int) -> int | None:
        """Choose where a cut ``thickness`` cells thick goes along ``axis``, or ``None``.

        Both halves must stay at least ``min_room`` long, and the cut may not cross a
        door in the two walls it runs into. Positions in the middle half are preferred
        so rooms come out balanced.
        """
        lo = rect.lo[axis] + self.min_room
        hi = rect.hi[axis] - thickness - self.min_room
        if hi < lo:
            return None
        allowed = np.ones(hi - lo + 1, dtype=bool)
        other = 1 - axis
        for side in (2 * other, 2 * other + 1):
            for start, stop in rect.doors[side]:
                # The cut [p, p + thickness) misses the padded door iff p + thickness <= start - margin
                # or p >= stop + margin.
                first_bad = start - DOOR_MARGIN - thickness + 1 - lo
                last_bad = stop + DOOR_MARGIN - 1 - lo
                allowed[max(first_bad, 0) : max(last_bad + 1, 0)] = False
        options = np.flatnonzero(allowed)
        if options.size == 0:
            return None
        quarter = (hi - lo) // 4
        middle = options[(options >= quarter) & (options <= hi - lo - quarter)]
        pool = middle if middle.size else options
        return lo + int(pool[self.rng.integers(pool.size)])

    def _door_starts(self, start: int, stop: int, count: int) -> list[int]:
        """Start cells of ``count`` doors along ``[start, stop)``, one per equal segment.

        Each door keeps one cell of wall between itself and the segment ends, so doors
        never merge with each other or sit flush in a corner.
        """
        edges = [start + k * (stop - start) // count for k in range(count + 1)]
        spans = [(a + 1, b - self.door_width - 1) for a, b in zip(edges[:-1], edges[1:], strict=True)]
        lows, highs = zip(*[(lo, hi) for lo, hi in spans if hi >= lo], strict=True)
        return [int(d) for d in self.rng.integers(lows, np.array(highs) + 1)]

    def _wall_with_doors(self, rect: _Rect, axis: int, at: int, count: int) -> list[tuple[int, int]]:
        """Draw a wall across ``rect`` at ``[at, at + wall)`` along ``axis``; return its doors."""
        other = 1 - axis
        b_lo, b_hi = rect.lo[other], rect.hi[other]
        t, dw, pad = self.wall, self.door_width, DOOR_CLEARANCE
        self.grid[_box(axis, at, at + t, b_lo, b_hi)] = OCCUPIED
        doors = []
        for d in self._door_starts(b_lo, b_hi, count):
            self.grid[_box(axis, at, at + t, d, d + dw)] = FREE
            self.keepout[_box(axis, at - pad, at + t + pad, d - pad, d + dw + pad)] = True
            doors.append((d, d + dw))
        return doors

    def _cut(self, rect: _Rect, axis: int, at: int, corridor: bool) -> list[_Rect]:
        """Cut ``rect`` across ``axis`` at ``at`` with a wall or a corridor; return the halves."""
        other = 1 - axis
        t = self.wall
        b_lo, b_hi = rect.lo[other], rect.hi[other]
        if corridor:
            strip_lo, strip_hi = at + t, at + t + self.corridor_width
            count = max(1, rect.size(other) // self.door_spacing)
            low_doors = self._wall_with_doors(rect, axis, at, count)
            high_doors = self._wall_with_doors(rect, axis, strip_hi, count)
            self.keepout[_box(axis, strip_lo, strip_hi, b_lo, b_hi)] = True
            # A corridor ending against another corridor's wall opens into it.
            for end, (w_lo, w_hi) in enumerate(((b_lo - t, b_lo), (b_hi, b_hi + t))):
                if rect.corridor[2 * other + end]:
                    opening = _box(axis, strip_lo, strip_hi, w_lo, w_hi)
                    self.grid[opening] = FREE
                    self.keepout[opening] = True
            high_start = strip_hi + t
        else:
            low_doors = high_doors = self._wall_with_doors(rect, axis, at, 1)
            high_start = at + t

        def half(
            lo_a: int,
            hi_a: int,
            low_side: list[tuple[int, int]],
            high_side: list[tuple[int, int]],
            low_c: bool,
            high_c: bool,
        ) -> _Rect:
            """One half of ``rect``: ``[lo_a, hi_a)`` along ``axis``, with the doors and
            corridor flags of its two ends along ``axis``; the other two sides are
            inherited from ``rect`` (only the doors that fall inside the half)."""
            lo = [0, 0]
            hi = [0, 0]
            lo[axis], hi[axis] = lo_a, hi_a
            lo[other], hi[other] = b_lo, b_hi
            doors: list[list[tuple[int, int]]] = [[], [], [], []]
            flags = list(rect.corridor)
            doors[2 * axis], doors[2 * axis + 1] = low_side, high_side
            flags[2 * axis], flags[2 * axis + 1] = low_c, high_c
            for side in (2 * other, 2 * other + 1):
                doors[side] = [d for d in rect.doors[side] if d[0] >= lo_a and d[1] <= hi_a]
            return _Rect((lo[0], lo[1]), (hi[0], hi[1]), tuple(doors), tuple(flags))

        low_end, high_end = 2 * axis, 2 * axis + 1
        below = half(rect.lo[axis], at, rect.doors[low_end], low_doors, rect.corridor[low_end], corridor)
        above = half(
            high_start, rect.hi[axis], high_doors, rect.doors[high_end], corridor, rect.corridor[high_end]
        )
        return [above, below]


def _paint_boxes(
    shape: tuple[int, int], rng: np.random.Generator, cells: np.ndarray, count: int, max_size: int
) -> np.ndarray:
    """Mask of ``count`` random rectangles, 1..``max_size`` a side, centred on random ``cells``.

    Rectangles are small, so instead of looping over them we loop over the at most
    ``max_size**2`` offsets inside a rectangle and paint that cell of every rectangle
    at once.
    """
    h, w = shape
    rows, cols = np.divmod(cells[rng.integers(0, cells.size, count)], w)
    heights = rng.integers(1, max_size + 1, count)
    widths = rng.integers(1, max_size + 1, count)
    top = rows - heights // 2
    left = cols - widths // 2
    mask = np.zeros(shape, dtype=bool)
    for dr in range(max_size):
        for dc in range(max_size):
            r, c = top + dr, left + dc
            keep = (dr < heights) & (dc < widths) & (r >= 0) & (r < h) & (c >= 0) & (c < w)
            mask[r[keep], c[keep]] = True
    return mask


def _add_clutter(
    grid: np.ndarray, keepout: np.ndarray, rng: np.random.Generator, fraction: float, max_size: int
) -> np.ndarray:
    """Return a mask of furniture blobs covering about ``fraction`` of the room floor.

    Blobs are clipped to the room floor, so they never land in corridors, doorways or
    walls. Overlaps and clipping waste part of each batch, so a few top-up batches are
    painted until the covered area is close to the target.
    """
    room = (grid == FREE) & ~keepout
    cells = np.flatnonzero(room)
    covered = np.zeros(grid.shape, dtype=bool)
    if cells.size == 0:
        return covered
    target = fraction * cells.size
    mean_area = ((max_size + 1) / 2.0) ** 2
    for _ in range(4):
        count = int(round((target - np.count_nonzero(covered)) / mean_area))
        if count <= 0:
            break
        covered |= _paint_boxes(grid.shape, rng, cells, count, max_size) & room
    return covered


def _neighbours_of(mask: np.ndarray) -> np.ndarray:
    """Cells 4-adjacent to ``mask`` (shifted copies; cheaper than a dilation)."""
    out = np.zeros_like(mask)
    out[1:, :] |= mask[:-1, :]
    out[:-1, :] |= mask[1:, :]
    out[:, 1:] |= mask[:, :-1]
    out[:, :-1] |= mask[:, 1:]
    return out


def _connect(grid: np.ndarray, clutter: np.ndarray) -> None:
    """Place ``clutter`` in ``grid`` without ever splitting the free space.

    Repeatedly label the free cells (4-connectivity); while there is more than one
    region, remove every furniture group (8-connected blob cluster) that borders a
    region other than the largest. Without furniture the floor is connected, so each
    round makes progress and the loop ends. As a last resort (which the layout makes
    unreachable) any free cells still cut off are filled with ``OCCUPIED``.
    """
    groups, _ = ndimage.label(clutter, structure=np.ones((3, 3), dtype=bool))
    free = (grid == FREE) & ~clutter
    while True:
        labels, count = ndimage.label(free)
        if count <= 1:
            break
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        stranded = (labels > 0) & (labels != int(np.argmax(sizes)))
        touching = np.unique(groups[_neighbours_of(stranded) & clutter])
        if touching.size == 0:
            grid[stranded] = OCCUPIED
            free &= ~stranded
            break
        remove = np.zeros(int(groups.max()) + 1, dtype=bool)
        remove[touching] = True
        undo = remove[groups]
        clutter &= ~undo
        free |= undo
    grid[clutter] = OCCUPIED


def _check_int(name: str, value: object, low: int, high: int) -> int:
    """Return ``value`` as an int, or raise ``ValueError`` if it is not one in ``[low, high]``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        number = operator.index(value)  # accepts int and numpy integers, rejects floats
    except TypeError:
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if not low <= number <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {number}")
    return number


def generate_indoor(
    height: int,
    width: int,
    seed: int,
    *,
    clutter: float = 0.02,
    min_room: int = 12,
    max_room: int = 40,
    wall: int = 2,
    door_width: int = 4,
    corridor_width: int = 5,
    corridor_span: int = 96,
    door_spacing: int = 30,
    furniture_size: int = 4,
) -> np.ndarray:
    """Generate a reproducible indoor ground-truth map of ``FREE`` and ``OCCUPIED`` cells.

    Args:
        height, width: map size in cells, each in [100, 2000].
        seed: non-negative seed for ``numpy.random.default_rng``; same seed and
            arguments give the same map.
        clutter: fraction of room floor (not corridors) covered by furniture, in [0, 0.3].
        min_room: no room is cut narrower than this many cells.
        max_room: rooms longer than this along a side are split further.
        wall: wall thickness in cells (1 or 2); the outer wall has the same thickness.
        door_width: width of every door in cells.
        corridor_width: width of the open strip of a corridor in cells.
        corridor_span: a region at least this long along its cut is cut by a corridor
            rather than a plain wall (smaller values give more corridors).
        door_spacing: corridor walls get one door per this many cells of length.
        furniture_size: largest side of a furniture blob in cells.

    Returns:
        ``uint8`` array of shape ``(height, width)``: the border is ``OCCUPIED`` and all
        ``FREE`` cells form one 4-connected region.

    Raises:
        ValueError: a size outside [100, 2000] or any argument out of its range.
    """
    height = _check_int("height", height, MIN_SIDE, MAX_SIDE)
    width = _check_int("width", width, MIN_SIDE, MAX_SIDE)
    seed = _check_int("seed", seed, 0, 2**63 - 1)
    wall = _check_int("wall", wall, 1, 2)
    door_width = _check_int("door_width", door_width, 1, 20)
    min_room = _check_int("min_room", min_room, max(door_width + 2, 4), 40)
    max_room = _check_int("max_room", max_room, 2 * min_room + wall, 400)
    corridor_width = _check_int("corridor_width", corridor_width, 1, 20)
    corridor_span = _check_int(
        "corridor_span", corridor_span, 2 * min_room + 2 * wall + corridor_width, 10**6
    )
    door_spacing = _check_int("door_spacing", door_spacing, door_width + 2, 10**6)
    furniture_size = _check_int("furniture_size", furniture_size, 1, 20)
    if isinstance(clutter, bool) or not isinstance(clutter, int | float | np.floating | np.integer):
        raise ValueError(f"clutter must be a number, got {clutter!r}")
    if not 0.0 <= float(clutter) <= 0.3:
        raise ValueError(f"clutter must be in [0, 0.3], got {clutter}")

    rng = np.random.default_rng(seed)
    layout = _Layout(
        (height, width),
        rng,
        min_room=min_room,
        max_room=max_room,
        wall=wall,
        door_width=door_width,
        corridor_width=corridor_width,
        corridor_span=corridor_span,
        door_spacing=door_spacing,
    )
    layout.build()
    grid = layout.grid
    blobs = _add_clutter(grid, layout.keepout, rng, float(clutter), furniture_size)
    _connect(grid, blobs)
    return grid
