"""The ``fleet`` command line.

``fleet explore`` runs one whole exploration in this process and writes its outputs;
``fleet maps`` lists the bundled maps. Run ``fleet <command> --help`` for options.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from agents.config import NOISE_RATE as NOISE_RATE  # re-exported (tests check it against agents.maddpg)
from agents.config import Config, ScorerConfig
from agents.explore import ExploreConfig, Explorer
from agents.observation import ObsSpec
from agents.policies import make_policy
from fleet import report
from fleet.arena import TrainingSettings, add_arena_arguments, add_training_arguments
from fleet.options import (
    DT,
    FOXGLOVE_PORT,
    TOKEN_ENV,
    Many,
    add_endpoints_argument,
    add_options,
    add_verbosity_arguments,
    nonnegative_float,
    nonnegative_int,
    option_values,
    option_words,
    port,
    positive_float,
    positive_int,
    settings_argv,
    settings_from,
    setup_logging,
    verbosity,
)
from fleet.rosbag import open_map
from fleet.settings import (
    POLICY_OPTIONS,
    ROSBAG_OPTIONS,
    RUN_OPTIONS,
    LiveSettings,
    RobotSettings,
    WatchSettings,
    WorldSettings,
    add_policy_arguments,
    add_robot_arguments,
    add_rosbag_arguments,
    add_run_arguments,
    add_watch_arguments,
    add_world_arguments,
)
from world.maps import MapError, bundled_maps, check_starts, load_map, random_starts
from world.sim import World, WorldConfig
from world.splits import load_maps

EVAL_JITTER = 5  # cells: training evaluations move fixed starts this far, as Table I's seeds 1-4 do


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet", description="Decentralized multi-robot exploration.")
    p.add_argument("--security", type=Path, default=None,
                   help="a security file (TLS + user/password, see 'fleet secure'); every process started inherits it "
                        "(also: environment variable FLEET_SECURITY)")
    add_verbosity_arguments(p)
    sub = p.add_subparsers(dest="command", required=True)
    fmt = argparse.ArgumentDefaultsHelpFormatter

    e = sub.add_parser("explore", help="run one exploration in this process", formatter_class=fmt)
    add_run_arguments(e)
    add_policy_arguments(e)
    e.add_argument("--json", action="store_true", help="print the metrics JSON as the last line of stdout")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    add_rosbag_arguments(e)
    e.set_defaults(func=cmd_explore)

    u = sub.add_parser("up", help="start a world process and one process per robot on this host",
                       formatter_class=fmt)
    add_run_arguments(u)
    add_policy_arguments(u)
    add_options(u, WorldSettings, ["clock"])
    u.add_argument("--speeds", type=nonnegative_float, nargs="+", action=Many, default=[],
                   help="realtime: cells per second of each robot (cycled); default as fast as possible")
    add_options(u, WorldSettings, ["tick_s"])
    u.add_argument("--kill", action="append", default=[], metavar="ID@WHEN",
                   help="SIGKILL robot ID (or the world: world@0.5, restarted from its saved state) when coverage "
                        "reaches WHEN (0.4) or after WHEN seconds (20s); repeatable")
    u.add_argument("--link", default=None, metavar="SPEC",
                   help="emulate a slow, lossy link between each robot and the world with a userspace relay per "
                        "robot, e.g. 'delay 50ms jitter 10ms loss 5%% rate 1mbit' (loss moves the links to UDP)")
    u.add_argument("--partition", action="append", default=[], metavar="ID@WHEN:SECONDS",
                   help="stall robot ID's link WHEN seconds into the run for SECONDS, then heal it "
                        "(ID@WHEN:SECONDS:cut closes its connections instead); repeatable")
    u.add_argument("--link-via", choices=("relay", "netns"), default="relay",
                   help="how --link and --partition act: 'relay', a userspace relay process per robot (no "
                        "privileges), or 'netns', each robot in a network namespace of its own behind a veth pair "
                        "shaped by tc (netem for delay, jitter and loss, where the kernel has it; tbf for a rate "
                        "alone) and set down for a partition (needs root and iproute2)")
    u.add_argument("--dashboard", type=port, nargs="?", const=WatchSettings.port, default=None, metavar="PORT",
                   help=f"serve a live web dashboard on 127.0.0.1:PORT (default {WatchSettings.port}); the token that "
                        f"guards kill and add is ${TOKEN_ENV} if set, else a fresh random one")
    u.add_argument("--foxglove", type=port, nargs="?", const=FOXGLOVE_PORT, default=None, metavar="PORT",
                   help="serve the run live to Foxglove (WebSocket, ROS 2 CDR: /map, poses, paths, /tf, coverage) "
                        f"on 127.0.0.1:PORT (default {FOXGLOVE_PORT})")
    add_options(u, WorldSettings, ["run"], run={"required": False, "default": "",
                                                "help": "run name (default: a fresh unique one)"})
    add_endpoints_argument(u, "--listen", "endpoints for the embedded router (default tcp/127.0.0.1:<free port>)",
                           default=[])
    add_endpoints_argument(u, "--connect", "use an existing Zenoh router instead", default=[])
    u.add_argument("--timeout", type=nonnegative_float, default=0.0,
                   help="stop the run after this many seconds of exploring (0: none)")
    u.add_argument("--json", action="store_true", help="print the metrics JSON as the last line of stdout")
    u.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    add_rosbag_arguments(u, "the fleet (by its world process: what it fused, every step in lock-step)")
    u.set_defaults(func=cmd_up)

    w = sub.add_parser("world", help="run the world-simulator process (multi-host fleets)", formatter_class=fmt)
    add_world_arguments(w)
    w.set_defaults(func=lambda a: _module_main("fleet.world_node", a))

    r = sub.add_parser("robot", help="run one robot process (multi-host fleets)", formatter_class=fmt)
    add_robot_arguments(r)
    r.set_defaults(func=lambda a: _module_main("fleet.robot_node", a))

    z = sub.add_parser("router", help="run a Zenoh router for a multi-host fleet", formatter_class=fmt)
    add_endpoints_argument(z, "--listen", default=["tcp/0.0.0.0:7447"])
    z.set_defaults(func=cmd_router)

    k = sub.add_parser("kill", help="SIGKILL one robot of a running fleet", formatter_class=fmt)
    add_fleet_locator(k)
    k.add_argument("robot", type=nonnegative_int)
    k.set_defaults(func=cmd_kill)

    j = sub.add_parser("join", help="start an extra robot into a running fleet", formatter_class=fmt)
    add_fleet_locator(j)
    add_policy_arguments(j)
    add_options(j, RobotSettings, ["robot", "start", "speed", "seed"],
                robot={"required": False, "default": None, "help": "robot id (default: the next free one)"},
                start={"help": "start cell R,C (default: a known free cell)"})
    j.set_defaults(func=cmd_join)

    t = sub.add_parser("train", help="train MADDPG or DDPG actors or the frontier scorer, in process or --distributed",
                       formatter_class=fmt)
    add_training_arguments(t)
    add_learner_arguments(t)
    t.add_argument("--distributed", action="store_true",
                   help="a trainer process fed by --arenas arena processes (world + robots) over Zenoh")
    t.add_argument("--arenas", type=nonnegative_int, default=1, help="with --distributed: local arenas to start")
    t.add_argument("--learner-thread", action="store_true",
                   help="MADDPG and DDPG in process: run the updates on a second thread of this process instead of "
                        "in a learner process (same results)")
    add_endpoints_argument(t, "--listen", "with --distributed: the trainer's endpoints (default: a free loopback port)")
    t.set_defaults(func=cmd_train)

    tr = sub.add_parser("trainer", help="a trainer process that arenas on any host join (fleet arena --connect)",
                        formatter_class=fmt)
    add_training_arguments(tr)
    add_learner_arguments(tr)
    add_endpoints_argument(tr, "--listen", "endpoints to listen on, e.g. tcp/0.0.0.0:7448", required=True)
    tr.add_argument("--arenas", type=nonnegative_int, default=0, help="local arenas to start as well")
    tr.set_defaults(func=cmd_train, distributed=True)

    ar = sub.add_parser("arena", help="one training arena (a world and its robots) joining a trainer",
                        formatter_class=fmt)
    add_arena_arguments(ar)
    ar.set_defaults(func=lambda args: _module_main("fleet.arena", args))

    v = sub.add_parser("eval", help="the paper's Table I (and Fig. 6), or the held-out generalization protocol",
                       formatter_class=fmt)
    v.add_argument("--table1", action="store_true", help="the paper's setting: room, starts (60,60) (150,150)")
    v.add_argument("--generalization", action="store_true",
                   help="the test maps of world.splits (or --maps DIR), intervals, every seed, ablations")
    v.add_argument("--maps", type=Path, help="instead: every .yaml map in this folder, random free starts")
    v.add_argument("--room", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "maps" /
                   "explore-bench" / "room.yaml", help="where the Explore-Bench room map is")
    v.add_argument("--seeds", type=positive_int, default=None, help="start seeds (default 1; --generalization 5)")
    v.add_argument("--methods", nargs="+", action=Many, default=None,
                   help="policies, NAME@untuned for a tuned one's constructor defaults (default: every method, "
                        "with an @untuned row beside each tuned one)")
    v.add_argument("--maddpg-weights", type=Path, help="MADDPG actors (default: the shipped ones)")
    v.add_argument("--ddpg-weights", type=Path, help="DDPG actors (default: the shipped ones)")
    v.add_argument("--out", type=Path, default=Path("runs") / "eval")
    v.add_argument("--json", action="store_true", help="print the results JSON as the last line of stdout")
    g = v.add_argument_group("--generalization")
    g.add_argument("--robots", type=positive_int, nargs="+", action=Many, default=[2, 4], help="robot counts")
    g.add_argument("--learned", action="append", default=[], metavar="NAME=DIR1,DIR2|GLOB",
                   help="a learned method, one folder of actor_<u>.npz per training seed; repeatable")
    g.add_argument("--split", choices=["test", "validation"], default="test",
                   help="which held-out set: test (reporting) or validation (every choice: checkpoints, settings)")
    g.add_argument("--test-maps", nargs="+", action=Many, metavar="NAME", help="only these maps of that set")
    g.add_argument("--bench-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "maps" /
                   "explore-bench", help="where the Explore-Bench maps are")
    g.add_argument("--no-ablations", action="store_true", help="skip random-init, constant and rule-only rows")
    g.add_argument("--inits", type=positive_int, default=3, help="random-init ablation: actors drawn")
    g.add_argument("--constant-grid", type=positive_int, default=8, help="constant ablation: base angles searched")
    g.add_argument("--constant-episodes", type=positive_int, default=6,
                   help="constant ablation: validation episodes per candidate")
    g.add_argument("--boot", type=positive_int, default=2000, help="bootstrap resamples")
    g.add_argument("--boot-seed", type=nonnegative_int, default=0, help="bootstrap seed")
    v.set_defaults(func=cmd_eval)

    rp = sub.add_parser("replay", help="a run's output folder as an animated GIF", formatter_class=fmt)
    rp.add_argument("dir", type=Path, help="the output folder of fleet explore / fleet up")
    rp.add_argument("--out", type=Path, default=None, help="GIF to write (default DIR/replay.gif)")
    rp.add_argument("--frames", type=positive_int, default=200, help="frames at most, evenly spaced in steps")
    rp.add_argument("--fps", type=positive_int, default=15)
    rp.add_argument("--width", type=positive_int, default=640, help="image width in pixels (about)")
    rp.add_argument("--quiet", action="store_true")
    rp.set_defaults(func=cmd_replay)

    wa = sub.add_parser("watch", help="a live web dashboard of a running fleet (on this or another host)",
                        formatter_class=fmt)
    add_watch_arguments(wa)
    wa.set_defaults(func=lambda args: _module_main("fleet.dashboard", args))

    sc = sub.add_parser("secure", help="write a self-signed TLS set and credentials for testing secured fleets",
                        formatter_class=fmt)
    sc.add_argument("dir", type=Path, help="folder to write ca.pem, node.pem/key, users.txt, security.yaml into")
    sc.add_argument("--host", nargs="+", action=Many, default=["127.0.0.1", "localhost"],
                    help="hosts (IPs or names) the node certificate is valid for")
    sc.add_argument("--user", default="fleet")
    sc.set_defaults(func=cmd_secure)

    x = sub.add_parser("export", help="a run's output folder as a ROS 2 bag (rosbag2, MCAP storage, Jazzy types)",
                       formatter_class=fmt)
    x.add_argument("dir", type=Path, help="the output folder of fleet explore / fleet up")
    x.add_argument("--rosbag", type=Path, required=True, metavar="BAG", help="the bag folder to write (must not exist)")
    x.add_argument("--dt", type=positive_float, default=DT, metavar="SECONDS", help="seconds per step (k -> k * dt)")
    x.add_argument("--every", type=nonnegative_int, default=0, metavar="N",
                   help="steps between path messages (0: about 50 per robot over the run)")
    x.add_argument("--map-every", type=nonnegative_int, default=0, metavar="N",
                   help="steps between /map messages, rebuilt by re-sensing along the trajectories on the run's "
                        "map (0: about 50 over the run)")
    x.add_argument("--final-map-only", action="store_true", help="no rebuilt maps: only the final fused map")
    x.set_defaults(func=cmd_export)

    ro = sub.add_parser("ros2", help="EXPERIMENTAL: publish a running fleet's ROS 2 topics over Zenoh as rmw_zenoh "
                                     "does (for ROS 2 nodes behind an rmw_zenohd router)", formatter_class=fmt)
    add_endpoints_argument(ro, "--connect", "the rmw_zenohd router, e.g. tcp/ROS_HOST:7447", required=True,
                           metavar="ENDPOINT")
    add_fleet_locator(ro, connect=False)
    add_endpoints_argument(ro, "--fleet-connect", "the fleet's Zenoh endpoints (with --run; default: --connect, a "
                           "fleet on the same router)", default=[], metavar="ENDPOINT")
    ro.add_argument("--map", default=None, help="the run's map, for its resolution and origin")
    ro.add_argument("--domain", type=nonnegative_int, default=0, help="ROS_DOMAIN_ID of the topics")
    ro.add_argument("--dt", type=positive_float, default=DT, metavar="SECONDS", help="seconds per step (k -> k * dt)")
    ro.set_defaults(func=cmd_ros2)

    m = sub.add_parser("maps", help="list the bundled maps")
    m.set_defaults(func=cmd_maps)
    return p


def training_arguments(args: argparse.Namespace) -> list[str]:
    """:func:`add_training_arguments`' values as command-line words, for spawning arenas."""
    return settings_argv(settings_from(TrainingSettings, args))


# The learner's options (agents.config): the scorer's own, the schedule, and the hyperparameters whose default
# depends on the algorithm and --paper (given as None: the config's own default).
SCORER_OPTIONS = ("temperature", "prior", "decide", "reward", "progress_weight", "teacher", "rollout_candidates",
                  "label_prob", "rollout_tau", "rollout_steps", "select_on", "stay_cost", "choice_gradient")
SCHEDULE_OPTIONS = ("episodes", "eval_every", "eval_episodes")
HYPER_OPTIONS = ("gamma", "tau", "lr_actor", "lr_critic", "utd", "batch_size", "envs")
RUNTIME_OPTIONS = ("device", "torch_threads", "overlap")


def add_learner_arguments(p: argparse.ArgumentParser) -> None:
    """``fleet train``'s and ``fleet trainer``'s learner options, from :mod:`agents.config`'s fields."""
    add_options(p, Config, ["algo"], algo={"choices": [*Config.ALGOS, *ScorerConfig.ALGOS]})
    add_options(p, ScorerConfig, SCORER_OPTIONS, **{name: {"default": None} for name in SCORER_OPTIONS})
    add_options(p, Config, SCHEDULE_OPTIONS)
    add_options(p, Config, HYPER_OPTIONS, **{name: {"default": None} for name in HYPER_OPTIONS})
    p.add_argument("--paper", action="store_true",
                   help="the paper's schedule: one environment, one update per transition (--envs 1 --utd 1)")
    add_options(p, Config, RUNTIME_OPTIONS)
    p.add_argument("--out", type=Path, default=None, help="output folder (default runs/train-<algo>-s<seed>)")
    p.add_argument("--resume", type=Path, help="a checkpoint.pt to continue from")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--json", action="store_true",
                   help="print episodes, transitions, updates, wall seconds and transitions/s as the last line")


def learner_config(args: argparse.Namespace) -> Config:
    """The learner's settings (an :class:`agents.config.Config`) that ``fleet train``'s options give; an option not
    given keeps the algorithm's own default (``--paper``: the paper's schedule). ValueError if they do not fit."""
    scorer = args.algo == "scorer"
    given = option_values(Config, args, ["algo", "noise_rate", *SCHEDULE_OPTIONS, *HYPER_OPTIONS, *RUNTIME_OPTIONS])
    if scorer:  # the scorer's own options; the other learners have none of them
        given |= option_values(ScorerConfig, args, SCORER_OPTIONS)
    kind = ScorerConfig if scorer else Config
    return (kind.paper if args.paper else kind)(seed=args.seed, **{k: v for k, v in given.items() if v is not None})


def add_fleet_locator(p: argparse.ArgumentParser, connect: bool = True) -> None:
    """Which running fleet a command talks to: its output folder, or its run name and Zenoh endpoints (``connect``:
    declare ``--connect`` for them; fleet ros2 has its own)."""
    p.add_argument("--fleet", type=Path, help="the output folder of a running 'fleet up' (reads fleet.json)")
    p.add_argument("--run", default="", help="run name (instead of --fleet)")
    if connect:
        add_endpoints_argument(p, "--connect", "Zenoh endpoints (instead of --fleet)", default=[])


def locate(args: argparse.Namespace) -> tuple[str, list[str]]:
    if args.fleet is not None:
        info_path = args.fleet / "fleet.json"
        try:
            info = json.loads(info_path.read_text())
            return info["run"], info["connect"]
        except (OSError, ValueError, KeyError) as exc:
            raise MapError(f"{info_path}: not the folder of a running fleet ({exc})") from None
    if not (args.run and args.connect):
        raise MapError("say which fleet: --fleet DIR, or --run NAME --connect ENDPOINT")
    return args.run, args.connect


def _module_main(module: str, args: argparse.Namespace) -> int:
    import importlib

    argv = sys.argv[sys.argv.index(args.command, 1) + 1:]  # what follows the subcommand (after global options)
    return importlib.import_module(module).main(argv)


def cmd_router(args: argparse.Namespace) -> int:
    import time

    from fleet.transport import Node, config_from_args

    with Node(config_from_args(args, "router")):
        print(f"fleet: Zenoh router on {', '.join(args.listen)} (Ctrl-C to stop)", file=sys.stderr)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            return 0


def cmd_kill(args: argparse.Namespace) -> int:
    import time

    from fleet import messages as msg
    from fleet.transport import Node, make_config

    run, connect = locate(args)
    with Node(make_config("client", connect=connect)) as node:
        key = msg.key(run, "alive", "robot", args.robot)
        if not node.alive_tokens(key):
            print(f"fleet: robot {args.robot} is not alive in run {run}", file=sys.stderr)
            return 1
        node.put(msg.key(run, "control"), msg.Control("kill", args.robot), must_arrive=True)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if not node.alive_tokens(key, timeout=0.5):
                print(f"fleet: robot {args.robot} killed", file=sys.stderr)
                return 0
            time.sleep(0.05)
    print(f"fleet: robot {args.robot} still alive after 5 s", file=sys.stderr)
    return 1


def cmd_join(args: argparse.Namespace) -> int:
    from fleet import messages as msg
    from fleet.robot_node import main as robot_main
    from fleet.transport import Node, make_config

    run, connect = locate(args)
    rid = args.robot
    with Node(make_config("client", connect=connect)) as node:
        if not node.alive_tokens(msg.key(run, "alive", "world")):
            print(f"fleet: no world is running in run {run}", file=sys.stderr)
            return 1
        alive = node.alive_tokens(msg.key(run, "alive", "robot", "*"))
        raw = node.query(msg.key(run, "world", "members"), timeout=2.0)
    if rid is None:
        used = {msg.key_id(k, "alive/robot") for k in alive}
        if raw is not None:
            used |= set(msg.decode(raw, msg.Status).alive)
        rid = max(used, default=-1) + 1
    robot = settings_from(RobotSettings, args, [*POLICY_OPTIONS, "start", "speed", "seed"], run=run, robot=rid,
                          join=True)
    print(f"fleet: robot {rid} joining run {run}", file=sys.stderr)
    return robot_main([*settings_argv(robot), *option_words(connect=list(connect))])


def cmd_up(args: argparse.Namespace) -> int:
    import signal

    from fleet.launcher import KillRule, Launch, up
    from fleet.link import LinkSpec, Partition

    # SIGTERM stops the fleet the way Ctrl-C does (results written, every child reaped), never orphans it.
    signal.signal(signal.SIGTERM, signal.default_int_handler)

    try:
        kills = [KillRule.parse(k) for k in args.kill]
        link = LinkSpec.parse(args.link) if args.link is not None else None
        partitions = [Partition.parse(p) for p in args.partition]
        if bad := [p.robot for p in partitions if p.robot >= args.robots]:
            raise ValueError(f"--partition names robot {bad[0]}, but the fleet has robots 0..{args.robots - 1}")
        if args.link_via == "netns" and any(p.cut for p in partitions):
            raise ValueError("--partition ...:cut closes a relay's connections; with --link-via netns a partition "
                             "sets the robot's veth down, its connections open as in a real outage: leave out ':cut'")
    except ValueError as exc:
        raise MapError(str(exc)) from None
    if args.link_via == "netns":
        from fleet.netns import NetnsError, check

        try:
            check(link)  # root, iproute2 and, for delay, jitter or loss, the kernel's netem: before anything starts
        except NetnsError as exc:
            print(f"fleet: error: {exc}", file=sys.stderr)
            return 2
    truth = open_map(args.map, keep_largest=args.keep_largest)  # fail here, clearly, before spawning anything
    if args.starts:
        if len(args.starts) != args.robots:
            raise MapError(f"--starts gives {len(args.starts)} cells for {args.robots} robots")
        check_starts(truth, list(args.starts))
    out = args.out or Path("runs") / f"{truth.name}-{args.policy}-s{args.seed}-up"
    world = settings_from(WorldSettings, args, [*RUN_OPTIONS, "clock", "tick_s", *ROSBAG_OPTIONS])
    if world.rosbag is not None:
        from fleet.world_core import check_bag_path

        world.rosbag = world.rosbag.resolve()  # the world process may run elsewhere one day; here it shares our folder
        check_bag_path(world.rosbag)  # fail here, before spawning anything
    launch = Launch(robots=args.robots, policy=args.policy, out=out, world=world,
                    robot=settings_from(RobotSettings, args, POLICY_OPTIONS),
                    speeds=args.speeds, run=args.run, listen=args.listen, connect=args.connect, kills=kills,
                    quiet=args.quiet, timeout_s=args.timeout, dashboard_port=args.dashboard, link=link,
                    partitions=partitions, link_seed=args.seed, link_via=args.link_via, foxglove_port=args.foxglove,
                    map=str(args.map))
    try:
        code, metrics = up(launch)
    except RuntimeError as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 1
    _summary(metrics, out, to=sys.stderr if args.json else sys.stdout)
    for p in metrics["processes"]:
        status = p["signal"] or f"exit {p['exit_code']}"
        print(f"  {p['name']}: pid {p['pid']}, {status}", file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report._jsonable(metrics)))
    return code


def cmd_train(args: argparse.Namespace) -> int:
    # Before torch loads OpenMP: idle OpenMP threads sleep instead of spinning, so that the learner process's
    # second thread (fleet.learner.ThreadSwitch) leaves the core to the environments when it is not needed.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from agents.actor_numpy import NumpyActor
    from agents.env import ExplorationEnv
    from agents.maddpg import CheckpointError, resolve_device, train
    from agents.scorer import train as train_scorer
    from agents.scorer_numpy import NumpyScorer
    from agents.scorer_rollout import train as train_rollout

    try:
        ObsSpec.of(args.obs, args.obs_size, args.obs_scales)
    except ValueError as exc:
        print(f"fleet train: error: {exc}", file=sys.stderr)
        return 2
    maps = load_maps(args.map, args.generated, args.seed)
    if args.starts:
        for truth in maps:
            check_starts(truth, list(args.starts))
    training = settings_from(TrainingSettings, args)
    env_cfg = training.env_config()
    # Fixed starts: evaluation moves them up to EVAL_JITTER cells (as Table I's seeds 1-4 do), so the
    # best checkpoint (out/best) is not picked on the very episode it will be tested on.
    eval_env = ExplorationEnv(maps, replace(env_cfg, start_jitter=EVAL_JITTER), seed=args.seed + 1)
    scorer = args.algo == "scorer"
    try:
        cfg = learner_config(args)
        resolve_device(cfg.device)
    except (ValueError, RuntimeError) as exc:
        print(f"fleet train: error: {exc}", file=sys.stderr)
        return 2
    rollout = scorer and cfg.teacher == "rollout"
    if scorer and cfg.stay_cost > 0 and (rollout or (getattr(args, "distributed", False) and cfg.decide == "goal")):
        print("fleet train: error: --stay-cost trains with the critic teacher only, and --distributed with --decide "
              "step only", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / f"train-{args.algo}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_config.json").write_text(json.dumps(
        {"command": sys.argv, "maps": [m.name for m in maps], "config": report._jsonable(vars(cfg)),
         "env": report._jsonable(vars(env_cfg))}, indent=2))
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, unit="ep", desc=f"train {args.algo}", file=sys.stderr)

    def progress(episode: int, row: dict) -> None:
        if bar is not None:
            bar.n = episode
            post = (f"reward {row['reward']:.0f}" if "reward" in row else f"labels {row['labels']}") + \
                f" cov {row['coverage']:.0%}"
            if row.get("eval_reward") is not None:
                post += f" eval {row['eval_reward']:.0f}"
            bar.set_postfix_str(post, refresh=False)
            bar.refresh()

    try:
        if getattr(args, "distributed", False):
            import signal

            from fleet.messages import check_run_name
            from fleet.trainer import serve
            from fleet.transport import free_port

            check_run_name(args.run)
            signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM: checkpoint, stop the arenas
            listen = args.listen or [f"tcp/127.0.0.1:{free_port()}"]
            from fleet.arena import learner_words

            held_out = selection_episodes(cfg) if scorer and cfg.select_on == "validation" else None
            summary = serve({"cfg": cfg, "eval_env": eval_env, "run": args.run, "out": out, "resume": args.resume,
                             "held_out": held_out}, listen, [], args.arenas,
                            settings_argv(training) + learner_words(cfg), progress)
            episodes, transitions, updates = summary["episodes"], summary["transitions"], summary["updates"]
            done = (f"{summary['transitions']} transitions ({summary['transitions_per_s']:.1f}/s), "
                    f"{summary['updates']} updates ({summary['updates_per_s']:.1f}/s)")
        else:
            from agents.explore import run_in_turn
            from fleet.workers import fork_map

            env = ExplorationEnv(maps, env_cfg, seed=args.seed)
            # evaluations on every core: forked workers, unless torch runs threads or a GPU (neither survives a fork)
            run_map = fork_map if cfg.torch_threads == 1 and resolve_device(cfg.device).type == "cpu" else run_in_turn
            if scorer:
                held_out = selection_episodes(cfg) if cfg.select_on == "validation" else None
                learn = train_rollout if rollout else train_scorer
                trainer = learn(cfg, env, eval_env, out, resume=args.resume, progress=progress, held_out=held_out,
                                run_map=run_map)
            else:
                from fleet.learner import ProcessLearner

                # the updates in a child process beside the environments (no GIL shared), unless told otherwise;
                # this fresh process runs torch on torch_threads only (train() sets them before its first op),
                # so with one a forked learner may use every core while the environments wait for it
                def process_learner(t):
                    return ProcessLearner(t, widen=cfg.torch_threads == 1)

                runner = process_learner if cfg.overlap and not args.learner_thread else None
                trainer = train(cfg, env, eval_env, out, resume=args.resume, progress=progress, runner=runner,
                                run_map=run_map)
            episodes, transitions, updates = trainer.episode, trainer.env_steps, trainer.updates
            done = f"{transitions} transitions, {updates} updates"
    except CheckpointError as exc:
        raise MapError(str(exc)) from None
    except (RuntimeError, ConnectionError) as exc:
        print(f"fleet train: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"fleet train: interrupted; the last checkpoint and actors are in {out}/", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    curve = {"column": "d98", "label": "D98 of each taught run"} if rollout else {}
    report.plot_training(out / "train.csv", out / "reward_curve.png", f"{args.algo.upper()}, {len(maps)} map(s)",
                         **curve)
    print(f"trained {episodes} episodes{'; ' + done if done else ''}; actors, checkpoint, train.csv and "
          f"reward_curve.png in {out}/")
    best = out / "best" / ("scorer.npz" if scorer else "actor_0.npz")
    if best.exists():
        meta = (NumpyScorer if scorer else NumpyActor).load(best).meta
        print(f"best evaluation: {meta.get('selected_by', '')}, episode {meta['episode']}: actors in {best.parent}/")
    if args.json:
        wall = time.perf_counter() - STARTED
        print(json.dumps({"episodes": episodes, "transitions": transitions, "updates": updates, "wall_s": wall,
                          "transitions_per_s": transitions / wall, "utd": cfg.utd, "batch_size": cfg.batch_size,
                          "envs": cfg.envs, "device": str(resolve_device(cfg.device))}))
    return 0


def selection_episodes(cfg) -> list:
    """The validation episodes a scorer's checkpoints are chosen on: every validation map, 2 and 4 robots,
    ``cfg.eval_episodes`` start seeds (the episodes ``fleet eval --generalization --split validation`` runs)."""
    from world import splits

    return splits.episodes([r.load() for r in splits.refs("validation")], (2, 4), cfg.eval_episodes)


def cmd_eval(args: argparse.Namespace) -> int:
    from fleet import evaluate as ev

    if args.generalization:
        from fleet import generalization

        if args.table1:
            raise MapError("say --table1 or --generalization, not both")
        args.seeds = args.seeds or 5
        args.out = args.out if args.out != Path("runs") / "eval" else Path("runs") / "generalization"
        return generalization.run(args)
    args.seeds = args.seeds or 1
    if bool(args.table1) == bool(args.maps):
        raise MapError("say --table1 (the paper's setting), --maps DIR or --generalization")
    maps = ev.table1_maps(args.room) if args.table1 else ev.folder_maps(args.maps)
    if not maps:
        raise MapError(f"{args.maps}: no .yaml maps")
    methods = args.methods or ev.default_methods()
    weights = {"maddpg": args.maddpg_weights, "ddpg": args.ddpg_weights}

    def progress(method: str, name: str, seed: int) -> None:
        print(f"  {method} on {name}, seed {seed}", file=sys.stderr, flush=True)

    result = ev.evaluate(maps, methods, args.seeds, args.out, weights, progress)
    title = "Table I (room, 2 robots at (60,60) and (150,150))" if args.table1 else f"maps in {args.maps}"
    out = sys.stderr if args.json else sys.stdout
    print(f"\n{title}, {args.seeds} seed(s), distances in cells:\n", file=out)
    print(ev.table(result["summary"], paper=bool(args.table1)), file=out)
    print(f"\nfigures (fig6_<method>.png, coverage_vs_distance.png) and eval.json in {args.out}/", file=out)
    if args.json:
        print(json.dumps(report._jsonable(result)))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from fleet.replay import render

    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(unit="frame", desc="replay", file=sys.stderr)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.update(done - bar.n)

    try:
        path = render(args.dir, args.out, frames=args.frames, fps=args.fps, width=args.width, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    print(f"replay: {path}")
    return 0


def cmd_secure(args: argparse.Namespace) -> int:
    from fleet.security import make_test_set

    path = make_test_set(args.dir, args.host, args.user)
    print(f"wrote {path} (and ca.pem, ca.key, node.pem, node.key, users.txt; mode 600)")
    print(f"use it on every host: fleet --security {path} up ...  (or FLEET_SECURITY={path})")
    print(f"keep {args.dir / 'ca.key'} off the robots: anyone holding it can mint trusted certificates")
    return 0


def cmd_maps(args: argparse.Namespace) -> int:
    for name, path in bundled_maps().items():
        truth = load_map(path)
        print(f"{name:20s} {truth.shape[0]}x{truth.shape[1]}  {path}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from fleet.rosbag import export_run

    t0 = time.perf_counter()
    done = export_run(args.dir, args.rosbag, dt=args.dt, every=args.every, map_every=args.map_every,
                      rebuild=not args.final_map_only)
    size = sum(f.stat().st_size for f in args.rosbag.iterdir())
    print(f"exported {args.dir} to {done['bag']}: {done['messages']} messages on {len(done['topics'])} topics, "
          f"{done['steps']} steps of {args.dt} s, {size / 1e6:.2f} MB, {time.perf_counter() - t0:.2f} s")
    for topic, n in done["topics"].items():
        print(f"  {topic}: {n}")
    return 0


def cmd_ros2(args: argparse.Namespace) -> int:
    from fleet.live import main as live_main

    if args.fleet is not None:
        run, fleet_connect = locate(args)
    elif args.run:
        run, fleet_connect = args.run, args.fleet_connect or args.connect
    else:
        raise MapError("say which fleet: --fleet DIR, or --run NAME [--fleet-connect ENDPOINT]")
    return live_main(settings_argv(LiveSettings(run=run, connect=list(fleet_connect), map=args.map,
                                                ros2=list(args.connect), domain=args.domain, dt=args.dt)))


def cmd_explore(args: argparse.Namespace) -> int:
    truth = open_map(args.map, keep_largest=args.keep_largest)
    if args.starts:
        if len(args.starts) != args.robots:
            raise MapError(f"--starts gives {len(args.starts)} cells for {args.robots} robots")
        starts = list(args.starts)
        check_starts(truth, starts)
    else:
        starts = random_starts(truth, args.robots, np.random.default_rng(args.seed))
    out = args.out or Path("runs") / f"{truth.name}-{args.policy}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)

    world = World(truth, starts, WorldConfig(args.sensor_range, args.fusion_period, args.comm_range, args.drop_rate,
                                             args.seed))
    policies = [make_policy(args.policy, min_frontier_size=args.min_frontier, robot=u, weights=args.weights)
                for u in range(len(starts))]
    config = ExploreConfig(args.target_coverage, args.max_steps, args.redecide_distance)
    explorer = Explorer(world, policies, config)
    progress = _progress_bar(args.quiet, args.target_coverage)
    goals = report.GoalLog()
    progress = _logging_goals(goals, explorer, progress)
    recorder = None
    if args.rosbag is not None:
        from fleet.rosbag import ExploreRecorder

        recorder = ExploreRecorder(args.rosbag, explorer, dt=args.rosbag_dt, every=args.rosbag_every,
                                   path_every=args.rosbag_path_every)
        progress = _recording(recorder, progress)
    result = explorer.run(progress=progress, stop_on_interrupt=True)
    if recorder is not None:
        bag = recorder.close()
        print(f"recorded {bag['messages']} messages to {bag['bag']}", file=sys.stderr)

    metrics = result.to_dict()
    metrics.update({"map": str(args.map), "map_name": truth.name, "map_shape": list(truth.shape),
                    "policy": args.policy, "seed": args.seed, "starts": [list(s) for s in starts],
                    "sensor_range": args.sensor_range, "fusion_period": args.fusion_period,
                    "comm_range": args.comm_range, "drop_rate": args.drop_rate, "resolution": truth.resolution,
                    "origin": list(truth.origin)})
    report.write_run(out, metrics, result.trails, result.curve, world.fused,
                     None if args.no_plot else world.known_map(), goals=goals.rows)
    _summary(metrics, out, to=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(report._jsonable(metrics)))
    if result.reason == "interrupted":
        return 130
    return 0 if result.reason in ("coverage", "no_reachable_frontier") else 1


def _logging_goals(log: report.GoalLog, explorer: Explorer,
                   progress: Callable[[float, int], None] | None) -> Callable[[float, int], None]:
    """A progress callback that logs the brains' goals after every step (``goals.csv``), then calls ``progress``."""

    def update(coverage: float, step: int) -> None:
        log.update(step, {u: b.goal for u, b in enumerate(explorer.brains)})
        if progress is not None:
            progress(coverage, step)

    return update


def _recording(recorder, progress):
    """A progress callback that records every step into the bag, then calls ``progress`` (if any)."""

    def update(coverage: float, step: int) -> None:
        recorder.record()
        if progress is not None:
            progress(coverage, step)

    return update


def _progress_bar(quiet: bool, target: float):
    """A tqdm bar of coverage (percent) on stderr, or ``None``."""
    if quiet or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bar = tqdm(total=round(100 * target), unit="%", desc="coverage", file=sys.stderr, leave=False)

    def update(coverage: float, step: int) -> None:
        bar.n = min(round(100 * coverage), bar.total)
        bar.set_postfix_str(f"step {step}", refresh=False)
        bar.refresh()
        if coverage >= target:
            bar.close()

    return update


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.1f}{unit}"


def _summary(m: dict, out: Path, to) -> None:
    if "wall_s" not in m:  # a run stopped before every robot came up has no exploration to sum up
        print(f"{m['reason']}: {m.get('note', 'no exploration')}", file=to)
        print(f"outputs in {out}/", file=to)
        return
    print(f"{m['reason']}: coverage {m['coverage']:.1%} after {m['steps']} steps, {m['wall_s']:.2f} s", file=to)
    print(f"D90 {_fmt(m['d90'])}  D98 {_fmt(m['d98'])} cells  overlap S_o {m['overlap']:.1%}  "
          f"decisions {m['decisions']}" + (f"  stayed {m['stays']} robot-steps" if m.get("stays") else ""), file=to)
    for r in m["robots"]:
        print(f"  robot {r['id']}: path {r['path_length']:.1f} cells, observed {r['cells_observed']} cells",
              file=to)
    print(f"outputs in {out}/", file=to)


STARTED = time.perf_counter()  # when this process imported the CLI: the start of a --json run's wall time


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(verbosity(args))
    try:
        if args.security is not None:
            from fleet.security import ENV, Security

            Security.load(args.security)  # a bad file fails here, clearly, before anything starts
            os.environ[ENV] = str(args.security.resolve())  # inherited by every process this one spawns
        return args.func(args)
    except (MapError, ValueError) as exc:
        print(f"fleet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # stdout closed early (e.g. piped into head): nothing left to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
