"""`fleet explore` end to end, as a user runs it: a real subprocess, real files."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agents.policies import DEFAULT_POLICY
from fleet import report
from fleet.cli import add_training_arguments, build_parser, training_arguments
from fleet.options import option_words

from .conftest import run_fleet


def test_explore_paper_setting_writes_outputs(tmp_path: Path, room_yaml: Path) -> None:
    out = tmp_path / "run"
    p = run_fleet("explore", "--map", str(room_yaml), "--robots", "2", "--starts", "60,60", "150,150",
                  "--policy", "greedy", "--seed", "1", "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout.strip().splitlines()[-1])
    for key in ("coverage", "d90", "d98", "overlap", "steps", "wall_s", "robots"):
        assert key in m
    assert m["coverage"] >= 0.98 and m["reason"] == "coverage"
    assert m["d90"] < m["d98"] <= m["distance"] + 1e-9
    assert [r["id"] for r in m["robots"]] == [0, 1]
    assert all(r["path_length"] > 0 and r["cells_observed"] > 0 for r in m["robots"])
    assert json.loads((out / "metrics.json").read_text())["d98"] == m["d98"]
    trails = report.read_trajectories(out / "trajectories.csv")
    assert trails[0][0] == (60, 60) and trails[1][0] == (150, 150)
    assert len(trails[0]) == m["robots"][0]["moves"] + 1
    with (out / "coverage.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["coverage"]) >= 0.98
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_defaults_just_work(tmp_path: Path) -> None:
    p = run_fleet("explore", "--out", str(tmp_path / "d"), "--json", "--no-plot")
    assert p.returncode == 0, p.stderr
    m = json.loads(p.stdout.strip().splitlines()[-1])
    assert m["map_name"] == "office" and m["policy"] == DEFAULT_POLICY and len(m["robots"]) == 2
    assert m["coverage"] >= 0.98


@pytest.mark.slow
def test_same_seed_same_result(tmp_path: Path) -> None:
    def once(tag: str, seed: int) -> tuple[dict, str]:
        out = tmp_path / tag
        p = run_fleet("explore", "--map", "office_cluttered", "--seed", str(seed), "--out", str(out), "--json",
                      "--no-plot", "--target-coverage", "0.7")  # some 1300 steps and 1000 decisions: a third of the run
        assert p.returncode == 0, p.stderr
        m = json.loads(p.stdout.strip().splitlines()[-1])
        for volatile in ("wall_s", "decision_s"):
            m.pop(volatile)
        return m, (out / "trajectories.csv").read_text()

    a, b, c = once("a", 3), once("b", 3), once("c", 4)
    assert a == b
    assert a[0]["starts"] != c[0]["starts"]


@pytest.mark.slow
def test_bad_inputs_give_clear_errors(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("explore", "--map", str(tmp_path / "missing.yaml"))
    assert p.returncode == 2 and "no such file" in p.stderr and "Traceback" not in p.stderr
    broken = tmp_path / "broken.pgm"
    broken.write_bytes(b"P5\n250 250\n255\n\x00\x01")
    p = run_fleet("explore", "--map", str(broken))
    assert p.returncode == 2 and "broken.pgm" in p.stderr and "Traceback" not in p.stderr
    p = run_fleet("explore", "--map", str(room_yaml), "--starts", "0,0", "150,150")
    assert p.returncode == 2 and "robot 0" in p.stderr and "not free" in p.stderr
    p = run_fleet("explore", "--map", str(room_yaml), "--starts", "60,60")
    assert p.returncode == 2 and "--starts" in p.stderr
    p = run_fleet("explore", "--map", str(room_yaml), "--starts", "600,60", "1,1")
    assert p.returncode == 2 and "outside" in p.stderr


def test_eval_table1_prints_table_and_figures(tmp_path: Path, room_yaml: Path) -> None:
    p = run_fleet("eval", "--table1", "--room", str(room_yaml), "--methods", "greedy", "cost_function@untuned",
                  "--seeds", "2", "--out", str(tmp_path / "ev"), "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(r["summary"]) == {"greedy", "cost_function@untuned"} and r["seeds"] == 2
    assert len(r["runs"]) == 4 and {x["seed"] for x in r["runs"]} == {0, 1}
    assert r["summary"]["cost_function@untuned"]["d98"]["mean"] < r["summary"]["greedy"]["d98"]["mean"]
    assert "| greedy |" in p.stderr and "865.2" in p.stderr and "568.4" in p.stderr  # the paper's figures beside ours
    for name in ("fig6_greedy.png", "fig6_cost_function@untuned.png", "coverage_vs_distance.png", "eval.json"):
        assert (tmp_path / "ev" / name).exists()


@pytest.mark.slow
def test_train_writes_log_curve_actors_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "tr"
    common = ["train", "--map", "office", "--episodes", "2", "--max-steps", "4", "--obs-size", "8", "--out", str(out),
              "--quiet", "--penalty", "2.5", "--starts", "5,5", "20,20", "--start-jitter", "2", "--eval-episodes", "2",
              "--gamma", "0.99", "--tau", "0.05", "--lr-actor", "1e-4", "--noise-rate", "0.2"]
    p = run_fleet(*common)
    assert p.returncode == 0, p.stderr
    for name in ("train.csv", "reward_curve.png", "checkpoint.pt", "actor_0.npz", "actor_1.npz", "train_config.json",
                 "best/actor_0.npz", "best/actor_1.npz"):
        assert (out / name).exists(), name
    config = json.loads((out / "train_config.json").read_text())
    assert (config["env"]["penalty"], config["env"]["start_jitter"], config["config"]["eval_episodes"]) == (2.5, 2, 2)
    hyper = [config["config"][k] for k in ("gamma", "tau", "lr_actor", "lr_critic", "noise_rate")]
    assert hyper == [0.99, 0.05, 1e-4, 5e-5, 0.2]  # lr_critic: the paper's default
    assert "best evaluation" in p.stdout
    p = run_fleet(*common[:4], "3", *common[5:], "--resume", str(out / "checkpoint.pt"))
    assert p.returncode == 0, p.stderr
    rows = (out / "train.csv").read_text().strip().splitlines()
    assert [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    p = run_fleet("explore", "--map", "office", "--policy", "learned", "--weights", str(out), "--max-steps", "50",
                  "--no-plot", "--json", "--out", str(tmp_path / "ex"))
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["policy"] == "learned" and 0 < r["steps"] <= 50 and r["coverage"] > 0, p.stderr
    # A barely trained actor may not finish in 50 steps: exit 1 then, and only then.
    assert (p.returncode, r["reason"]) in ((0, "coverage"), (0, "no_reachable_frontier"), (1, "step_limit")), p.stderr
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    p = run_fleet(*common, "--resume", str(tmp_path / "bad.pt"))
    assert p.returncode == 2 and "bad.pt" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.slow
def test_replay_renders_the_run_as_a_gif(tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "run"
    assert run_fleet("explore", "--map", "office", "--seed", "2", "--out", str(out), "--quiet").returncode == 0
    p = run_fleet("replay", str(out), "--frames", "40", "--quiet")
    assert p.returncode == 0, p.stderr
    with Image.open(out / "replay.gif") as im:
        assert im.n_frames == 40
        first = np.asarray(im.convert("RGB"))
        im.seek(im.n_frames - 1)
        last = np.asarray(im.convert("RGB"))
    white = (first == 255).all(axis=2).sum(), (last == 255).all(axis=2).sum()
    assert white[1] > 2 * white[0]  # the known free space grew over the replay
    bad = run_fleet("replay", str(tmp_path))
    assert bad.returncode != 0 and "not a run's output folder" in bad.stderr


def test_arenas_get_the_training_environment() -> None:
    """What `fleet train --distributed` passes its arenas parses back to the same environment."""
    from fleet.arena import add_arena_arguments
    from fleet.cli import add_training_arguments, training_arguments

    train = argparse.ArgumentParser()
    add_training_arguments(train)
    t = train.parse_args(["--map", "room", "--penalty", "2.5", "--direction-weight", "4", "--starts", "3,4", "5,6",
                          "--start-jitter", "3", "--info-weight", "0.02", "--noise-rate", "0.2"])
    arena = argparse.ArgumentParser()
    add_arena_arguments(arena)
    a = arena.parse_args([*training_arguments(t), "--connect", "tcp/127.0.0.1:1"])
    assert (a.penalty, a.direction_weight, a.starts, a.map, a.start_jitter, a.info_weight, a.noise_rate) == (
        2.5, 4.0, [(3, 4), (5, 6)], ["room"], 3, 0.02, 0.2)


def test_noise_rate_default_is_the_learners() -> None:
    """The CLI's torch-free copy of the paper's noise rate agrees with the learner's default."""
    from agents.maddpg import Config
    from fleet.cli import NOISE_RATE

    assert Config().noise_rate == NOISE_RATE


def test_negative_step_limit_is_refused() -> None:
    """It was accepted: the robots never moved and the run exited 1 with empty metrics."""
    p = run_fleet("explore", "--max-steps", "-5", "--no-plot")
    assert p.returncode == 2 and "--max-steps: expected a non-negative integer, got -5" in p.stderr


BAD_NUMBERS = [
    (["explore", "--seed=-1"], "non-negative integer"),
    (["explore", "--fusion-period=-1"], "non-negative integer"),
    (["explore", "--target-coverage=0"], "number > 0"),
    (["explore", "--redecide-distance=-2"], "number >= 0"),
    (["explore", "--comm-range=nan"], "finite number"),
    (["up", "--speeds", "10", "-5"], "number >= 0"),
    (["up", "--tick=0"], "number > 0"),
    (["up", "--timeout=-1"], "number >= 0"),
    (["up", "--dashboard=70000"], "TCP port"),
    (["kill", "-1", "--run", "r"], "non-negative integer"),
    (["join", "--speed=-3"], "number >= 0"),
    (["join", "--robot=-2"], "non-negative integer"),
    (["train", "--seed=-1"], "non-negative integer"),
    (["train", "--arenas=-1"], "non-negative integer"),
    (["trainer", "--listen", "tcp/127.0.0.1:1", "--arenas=-1"], "non-negative integer"),
    (["world", "--run", "r", "--state-every=-1"], "non-negative integer"),
    (["world", "--run", "r", "--startup-timeout=0"], "number > 0"),
    (["robot", "--run", "r", "--robot", "0", "--world-timeout=0"], "number > 0"),
    (["robot", "--run", "r", "--robot", "0", "--min-frontier=0"], "positive integer"),
    (["arena", "--connect", "tcp/127.0.0.1:1", "--trainer-timeout=-1"], "number > 0"),
    (["watch", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--port=0"], "TCP port"),
    (["replay", "d", "--fps=0"], "positive integer"),
    (["eval", "--seeds=x"], "expected an integer, got 'x'"),
]


@pytest.mark.parametrize(("argv", "why"), BAD_NUMBERS, ids=[" ".join(a) for a, _ in BAD_NUMBERS])
def test_bad_numbers_exit_2_with_a_clear_message(argv: list[str], why: str, capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exited:
        build_parser().parse_args(argv)
    assert exited.value.code == 2
    assert why in capsys.readouterr().err


def test_every_numeric_option_is_checked() -> None:
    """No command takes a bare int or float: each number has a type that says what it must be."""

    def actions(parser: argparse.ArgumentParser, path: str):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    yield from actions(sub, f"{path} {name}")
            else:
                yield path, a

    bare = [f"{path} {a.dest}" for path, a in actions(build_parser(), "fleet") if a.type in (int, float)]
    assert bare == []


def test_generated_values_that_start_with_a_dash_parse_back() -> None:
    """option_words writes --name=value, one word per list item, which the child's parser reads back whole."""
    from fleet.arena import add_arena_arguments
    from fleet.cli import add_watch_arguments
    from fleet.robot_node import add_robot_arguments

    robot = argparse.ArgumentParser()
    add_robot_arguments(robot)
    r = robot.parse_args(option_words(run="-run", connect=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], robot=0,
                                      weights="-w", join=True, speed=0.0))
    assert (r.run, r.connect, r.weights, r.join) == ("-run", ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], "-w", True)
    train = argparse.ArgumentParser()
    add_training_arguments(train)
    t = train.parse_args(["--map=-a.yaml", "--map", "b.yaml", "--run=-train"])
    arena = argparse.ArgumentParser()
    add_arena_arguments(arena)
    a = arena.parse_args([*training_arguments(t), *option_words(run=t.run, connect=["tcp/127.0.0.1:1"])])
    assert (a.map, a.run) == (["-a.yaml", "b.yaml"], "-train")  # the first --map replaced the default
    watch = argparse.ArgumentParser()
    add_watch_arguments(watch)
    w = watch.parse_args(["--run=-r", "--connect=tcp/127.0.0.1:1", "--token=-typed"])  # a user typing a '-' token
    assert (w.run, w.token) == ("-r", "-typed")


def test_setup_logging_prints_plain_lines_and_obeys_verbose_and_quiet(capsys: pytest.CaptureFixture) -> None:
    import logging

    from fleet.cli import build_parser
    from fleet.options import setup_logging, verbosity

    log = logging.getLogger("fleet.launcher")
    try:
        setup_logging(verbosity(build_parser().parse_args(["maps"])))
        log.info("fleet: shown")
        log.debug("fleet: hidden")
        setup_logging(verbosity(build_parser().parse_args(["-v", "maps"])))
        log.debug("fleet: debug shown")
        setup_logging(verbosity(build_parser().parse_args(["-q", "maps"])))
        log.info("fleet: quiet hides this")
        log.warning("fleet: warnings stay")
        assert capsys.readouterr().err == "fleet: shown\nfleet: debug shown\nfleet: warnings stay\n"
        assert verbosity(build_parser().parse_args(["train", "--quiet"])) == -1  # the subcommand's own --quiet
    finally:
        setup_logging()
