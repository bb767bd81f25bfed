"""Settings dataclasses as options: each one's command line parses back to the same settings, and what the
CLI and the launcher write for a child process is what the child reads."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import pytest

from fleet.cli import build_parser
from fleet.options import option_words, options, settings_argv, settings_from
from fleet.settings import (
    POLICY_OPTIONS,
    ROSBAG_OPTIONS,
    RUN_OPTIONS,
    RobotSettings,
    WorldSettings,
    add_robot_arguments,
    add_world_arguments,
)


def parser(add: Callable[[argparse.ArgumentParser], None]) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add(p)
    return p


WORLDS = [
    WorldSettings(run="r"),
    WorldSettings(run="-r", map="room", robots=4, out=Path("o"), starts=[(1, 2), (3, 4), (5, 6), (7, 8)], seed=3,
                  clock="realtime", sensor_range=20, fusion_period=0, comm_range=2.5, drop_rate=0.25,
                  target_coverage=0.9, max_steps=7, tick_s=0.05, startup_timeout_s=5.0, keep_largest=True, plot=False,
                  policy="greedy", state_every=0, state_interval_s=1.5, resume=Path("s.npz"), rosbag=Path("/b"),
                  rosbag_every=2, rosbag_path_every=3, rosbag_dt=0.5),
]
ROBOTS = [
    RobotSettings(run="r"),
    RobotSettings(run="-r", robot=3, policy="greedy", start=(4, 5), speed=1.5, min_frontier=2, redecide_distance=3.0,
                  world_timeout_s=9.0, join=True, seed=7, weights="-w"),
]
CASES = [(s, add_world_arguments) for s in WORLDS] + [(s, add_robot_arguments) for s in ROBOTS]


@pytest.mark.parametrize("every", [False, True])
@pytest.mark.parametrize(("settings", "add"), CASES, ids=[f"{type(s).__name__}{i}" for i, (s, _) in enumerate(CASES)])
def test_settings_parse_back_from_their_command_line(settings: object, add: Callable, every: bool) -> None:
    argv = settings_argv(settings, every=every)
    assert settings_from(type(settings), parser(add).parse_args([*argv, "--connect=tcp/127.0.0.1:1"])) == settings


def test_only_what_differs_from_the_default_is_written() -> None:
    assert settings_argv(RobotSettings(run="r", robot=0)) == ["--run=r", "--robot=0"]  # required: always
    assert settings_argv(WorldSettings(run="r", plot=False, starts=[(1, 2)])) == [
        "--run=r", "--out=runs/r", "--starts=1,2", "--no-plot"]


def test_every_option_of_a_process_comes_from_its_settings() -> None:
    """Apart from its Zenoh endpoints, a child process's parser declares exactly its settings' options."""
    for settings, add in ((WorldSettings, add_world_arguments), (RobotSettings, add_robot_arguments)):
        declared = {a.dest for a in parser(add)._actions} - {"help", "connect", "listen"}
        assert declared == {o.dest for o in options(settings).values()}


def test_what_fleet_up_launches_is_what_the_user_asked_for() -> None:
    """fleet up's options -> the launch -> the world's and each robot's command line -> the same settings."""
    from fleet.launcher import Launch

    args = build_parser().parse_args(
        ["up", "--map", "room", "--robots", "3", "--starts", "1,2", "3,4", "5,6", "--seed", "4", "--clock", "realtime",
         "--tick", "0.1", "--fusion-period", "2", "--comm-range", "30", "--drop-rate", "0.1", "--max-steps", "9",
         "--no-plot", "--keep-largest", "--policy", "greedy", "--min-frontier", "3", "--redecide-distance", "4",
         "--weights", "w", "--speeds", "1", "2", "--rosbag", "bag", "--rosbag-every", "5"])
    launch = Launch(robots=args.robots, policy=args.policy, out=Path("o"), speeds=args.speeds,
                    world=settings_from(WorldSettings, args, [*RUN_OPTIONS, "clock", "tick_s", *ROSBAG_OPTIONS]),
                    robot=settings_from(RobotSettings, args, POLICY_OPTIONS))
    world = settings_from(WorldSettings, parser(add_world_arguments).parse_args(
        settings_argv(launch.world_settings("run1"))))
    assert world == WorldSettings(run="run1", map="room", robots=3, out=Path("o"), starts=[(1, 2), (3, 4), (5, 6)],
                                  seed=4, clock="realtime", tick_s=0.1, fusion_period=2, comm_range=30.0,
                                  drop_rate=0.1, max_steps=9, plot=False, keep_largest=True, policy="greedy",
                                  rosbag=Path("bag"), rosbag_every=5)
    for u, speed in enumerate([1.0, 2.0, 1.0]):
        robot = settings_from(RobotSettings, parser(add_robot_arguments).parse_args(
            [*settings_argv(launch.robot_settings("run1", u)), *option_words(connect=["tcp/127.0.0.1:1"])]))
        assert robot == RobotSettings(run="run1", robot=u, policy="greedy", speed=speed, min_frontier=3,
                                      redecide_distance=4.0, weights="w")


def test_a_value_the_command_line_cannot_say_is_refused() -> None:
    with pytest.raises(ValueError, match="--run"):
        settings_argv(RobotSettings(run=None))  # type: ignore[arg-type]
