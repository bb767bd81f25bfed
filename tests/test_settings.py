"""Settings dataclasses as options: each one's command line parses back to the same settings, and what the
CLI and the launcher write for a child process is what the child reads."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import pytest

from agents.config import Config, ScorerConfig
from agents.env import EnvConfig
from fleet.arena import ArenaSettings, TrainingSettings, add_arena_arguments, add_training_arguments
from fleet.cli import build_parser
from fleet.link import LinkSettings
from fleet.live import add_arguments as add_live_arguments
from fleet.options import add_options, option_words, options, settings_argv, settings_from
from fleet.settings import (
    POLICY_OPTIONS,
    ROSBAG_OPTIONS,
    RUN_OPTIONS,
    LiveSettings,
    RobotSettings,
    TrainRobotSettings,
    WatchSettings,
    WorldSettings,
    add_robot_arguments,
    add_train_robot_arguments,
    add_watch_arguments,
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
TRAININGS = [
    TrainingSettings(),
    TrainingSettings(run="-t", maps=["-a.yaml", "room"], generated=3, robots=4, starts=((1, 2), (3, 4)), seed=5,
                     obs="egocentric", obs_size=8, obs_scales=(1, 2), max_steps=7, max_moves=3, direction_weight=4.0,
                     info_weight=0.02, penalty=2.5, start_jitter=3, noise_rate=0.2),
]
ARENAS = [ArenaSettings(arena=0), ArenaSettings(run="r", maps=["office"], arena=7, trainer_timeout_s=5.0)]
WATCHES = [WatchSettings(run="r", connect=["tcp/127.0.0.1:1"]),
           WatchSettings(run="-r", connect=["a", "b"], host="0.0.0.0", port=1, token="-t", foxglove=2, map="room")]
LIVES = [LiveSettings(run="r", connect=["a"], foxglove=1),
         LiveSettings(run="-r", connect=["a", "b"], map="m", host="h", ros2=["c", "d"], domain=3, dt=0.5,
                      until_done=True)]
LINKS = [LinkSettings(listen="tcp/127.0.0.1:1", to="tcp/127.0.0.1:2"),
         LinkSettings(listen="udp/a:1", to="udp/b:2", spec="delay 5ms loss 5%", seed=3, cut=True)]
TRAIN_ROBOTS = [TrainRobotSettings("t", "t-a1", 0), TrainRobotSettings("-t", "-t-a1", 2, seed=9, world_timeout_s=3.0)]
CASES = ([(s, add_world_arguments) for s in WORLDS] + [(s, add_robot_arguments) for s in ROBOTS]
         + [(s, add_training_arguments) for s in TRAININGS] + [(s, add_arena_arguments) for s in ARENAS]
         + [(s, add_train_robot_arguments) for s in TRAIN_ROBOTS] + [(s, add_watch_arguments) for s in WATCHES]
         + [(s, add_live_arguments) for s in LIVES]
         + [(s, lambda p: add_options(p, LinkSettings)) for s in LINKS])


@pytest.mark.parametrize("every", [False, True])
@pytest.mark.parametrize(("settings", "add"), CASES, ids=[f"{type(s).__name__}{i}" for i, (s, _) in enumerate(CASES)])
def test_settings_parse_back_from_their_command_line(settings: object, add: Callable, every: bool) -> None:
    p = parser(add)
    zenoh = [] if "connect" in {o.name for o in options(type(settings)).values()} or \
        not any(a.dest == "connect" for a in p._actions) else ["--connect=tcp/127.0.0.1:1"]
    assert settings_from(type(settings), p.parse_args([*settings_argv(settings, every=every), *zenoh])) == settings


def test_only_what_differs_from_the_default_is_written() -> None:
    assert settings_argv(RobotSettings(run="r", robot=0)) == ["--run=r", "--robot=0"]  # required: always
    assert settings_argv(WorldSettings(run="r", plot=False, starts=[(1, 2)])) == [
        "--run=r", "--out=runs/r", "--starts=1,2", "--no-plot"]


def test_every_option_of_a_process_comes_from_its_settings() -> None:
    """Apart from its Zenoh session's options (endpoints, lease) and an arena's log folder, a process's parser declares
    exactly its settings' options."""
    for settings, add in ((WorldSettings, add_world_arguments), (RobotSettings, add_robot_arguments),
                          (TrainingSettings, add_training_arguments), (ArenaSettings, add_arena_arguments),
                          (TrainRobotSettings, add_train_robot_arguments), (WatchSettings, add_watch_arguments),
                          (LiveSettings, add_live_arguments)):
        declared, held = {a.dest for a in parser(add)._actions}, {o.dest for o in options(settings).values()}
        assert held <= declared and declared - held <= {"help", "connect", "listen", "lease", "logs"}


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


def test_what_fleet_train_gives_its_arenas_is_its_environment() -> None:
    """fleet train's options -> the arenas' command line -> the same training settings and environment."""
    from fleet.cli import training_arguments

    args = build_parser().parse_args(
        ["train", "--map", "room", "office", "--robots", "3", "--starts", "3,4", "5,6", "7,8", "--seed", "2",
         "--obs", "egocentric", "--obs-scales", "1", "8", "--max-moves", "4", "--penalty", "2.5", "--info-weight",
         "0.02", "--start-jitter", "3", "--noise-rate", "0.2", "--run", "t1", "--episodes", "5"])
    training = settings_from(TrainingSettings, args)
    arena = settings_from(ArenaSettings, parser(add_arena_arguments).parse_args(
        [*training_arguments(args), *option_words(arena=1, connect=["tcp/127.0.0.1:1"])]))
    assert arena == ArenaSettings(**vars(training), arena=1)
    assert arena.env_config() == training.env_config() == EnvConfig(
        n_robots=3, obs="egocentric", obs_scales=(1, 8), max_moves=4, penalty=2.5, info_weight=0.02,
        starts=((3, 4), (5, 6), (7, 8)), start_jitter=3)
    assert (arena.run, arena.maps, arena.seed, arena.noise_rate) == ("t1", ["room", "office"], 2, 0.2)


def test_the_training_options_default_to_the_environments() -> None:
    """One default per setting: the command line's is agents.env.EnvConfig's (and the learner's noise rate)."""
    from agents.config import NOISE_RATE

    assert TrainingSettings().env_config() == EnvConfig()
    assert TrainingSettings().noise_rate == NOISE_RATE


LEARNERS = [
    ([], Config()),
    (["--seed", "2", "--episodes", "7", "--gamma", "0.9", "--no-overlap", "--device", "auto", "--noise-rate", "0.2"],
     Config(seed=2, episodes=7, gamma=0.9, overlap=False, device="auto", noise_rate=0.2)),
    (["--algo", "ddpg", "--paper", "--temperature", "0.3", "--batch-size", "9"],  # a scorer option: not ddpg's
     Config.paper(algo="ddpg", batch_size=9)),
    (["--algo", "scorer", "--lr-actor", "1e-4", "--tau", "0.5", "--temperature", "0.3", "--teacher", "rollout",
      "--eval-every", "3"],
     ScorerConfig(lr_actor=1e-4, tau=0.5, temperature=0.3, teacher="rollout", eval_every=3)),
    (["--algo", "scorer", "--paper"], ScorerConfig.paper()),
]


@pytest.mark.parametrize(("argv", "config"), LEARNERS, ids=[" ".join(a) or "defaults" for a, _ in LEARNERS])
def test_the_learner_gets_what_fleet_train_was_told(argv: list[str], config: Config) -> None:
    """An option given sets its field; one not given keeps the algorithm's own default (the scorer has its own)."""
    from fleet.cli import learner_config

    assert learner_config(build_parser().parse_args(["train", *argv])) == config
