"""Render an exported bag as a picture, read back from the bag alone: its last ``/map`` and every robot's poses.

What a ROS viewer would show, without one (none runs on this machine): the occupancy grid decoded from
CDR under ROS's convention (-1 unknown, 0 free, 100 occupied; row 0 at the bottom), and the poses turned
back into cells with the grid's resolution and origin.

    fleet explore --map ../shared/maps/explore-bench/room.yaml --starts 60,60 150,150 --out runs/room
    fleet export runs/room --rosbag runs/room-bag
    python scripts/render_bag.py runs/room-bag docs/room_bag.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader

from fleet import report
from fleet.rosbag import from_ros, typestore


def read(bag: Path) -> tuple[np.ndarray, dict[str, list[tuple[int, int]]], int]:
    """The last /map as cell states, each /robot_<i>/pose topic's cells in order, and the message count."""
    ts, grid, poses, count = typestore(), None, {}, 0
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            count += 1
            if conn.topic == "/map":
                grid = ts.deserialize_cdr(raw, conn.msgtype)
            elif conn.topic.endswith("/pose"):
                poses.setdefault(conn.topic, []).append(ts.deserialize_cdr(raw, conn.msgtype).pose.position)
    if grid is None:
        raise SystemExit(f"{bag}: no /map in the bag")
    info = grid.info
    h, w, res = int(info.height), int(info.width), float(info.resolution)
    cells = from_ros(grid.data, h, w)
    ox, oy = info.origin.position.x, info.origin.position.y
    trails = {t: [(h - 1 - int((p.y - oy) / res), int((p.x - ox) / res)) for p in ps] for t, ps in poses.items()}
    return cells, trails, count


def main(argv: list[str] | None = None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bag", type=Path)
    p.add_argument("out", type=Path)
    a = p.parse_args(argv)
    cells, trails, count = read(a.bag)
    title = f"{a.bag.name}: last /map and {len(trails)} robots' poses, read back from the bag ({count} messages)"
    out = report.plot_map(a.out, cells, [trails[t] for t in sorted(trails)], title)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
