"""The evaluation protocol: a disjoint split, honest statistics, ablations on the very same episodes, tuning."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.actor_numpy import NumpyActor
from agents.policies import make_policy, tuned
from fleet import generalization as gen
from fleet.stats import bootstrap_mean, iqm
from tests.conftest import EXPLORE_BENCH
from world import splits
from world.generate import generate_indoor
from world.maps import GroundTruth, MapError, load_map, save_map

ROOT = Path(__file__).resolve().parents[1]


def tiny(seed: int, name: str) -> GroundTruth:
    return GroundTruth(generate_indoor(100, 100, seed), 0.1, name)


def toy_actors(folder: Path, seed: int) -> Path:
    """Two small random actors (obs_size 8) in ``folder``, as training would export them."""
    rng = np.random.default_rng(seed)
    for u in range(2):
        ws = [rng.normal(0, 0.1, (16, 4 * 8 * 8 + 2)), rng.normal(0, 0.1, (1, 16))]
        NumpyActor(ws, [np.zeros(16), np.zeros(1)], {"obs_size": 8, "direction_weight": 10.0}).save(
            folder / f"actor_{u}.npz")
    return folder


# --- the split --------------------------------------------------------------------------------------------


def test_split_is_disjoint_by_name_seed_and_content() -> None:
    sets = {s: splits.refs(s) for s in splits.SETS}
    names = {s: {r.name for r in refs} for s, refs in sets.items()}
    assert not (names["train"] & names["validation"] or names["train"] & names["test"]
                or names["validation"] & names["test"])
    ranges = list(splits.SEEDS.values())
    assert all(max(a.start, b.start) >= min(a.stop, b.stop) for i, a in enumerate(ranges) for b in ranges[i + 1:])
    for s, refs in sets.items():
        assert all(splits.which_set(r.seed) == s for r in refs if r.source == "generated")
        assert all(splits.SIDES[0] <= side <= splits.SIDES[1] for r in refs if r.source == "generated"
                   for side in splits.generated_size(r.seed))
    bench = EXPLORE_BENCH.exists()
    held = {s: [r.load(EXPLORE_BENCH) for r in sets[s] if bench or r.source != "explore-bench"]
            for s in ("validation", "test")}
    seen = splits.seen_maps(EXPLORE_BENCH)
    assert len(seen) >= 42 + (3 if bench else 0)  # 20 generated training seeds at two sizes, office(s), ...
    val = {splits.content_hash(m) for m in held["validation"]}
    test = {splits.content_hash(m) for m in held["test"]}
    assert len(test) == len(held["test"]) and not test & val
    assert all(splits.match(m, seen) is None for m in held["test"])  # neither equal nor 90% alike
    assert splits.match(load_map("office"), seen) == "train:office"


def test_check_unseen_refuses_a_training_map_under_another_name_or_retouched() -> None:
    renamed = GroundTruth(splits.generated(0).cells, 0.1, "my_new_map")
    with pytest.raises(MapError, match="train:gen0"):
        splits.check_unseen([renamed, tiny(2_000_000, "fine")])
    touched = generate_indoor(250, 250, 7, clutter=0.05)  # the office's walls, other furniture
    with pytest.raises(MapError, match="office|generated7"):
        splits.check_unseen([GroundTruth(touched, 0.1, "retouched")])


def test_training_cannot_generate_validation_or_test_maps() -> None:
    with pytest.raises(MapError, match="training range"):
        splits.load_maps(["generated"], generated=2, seed=splits.TEST_SEEDS.start)
    assert len(splits.load_maps(["generated"], generated=1, seed=0)) == 1


def test_generated_maps_are_seeded() -> None:
    a, b = splits.generated(1_000_000), splits.generated(1_000_000)
    assert a.name == b.name and np.array_equal(a.cells, b.cells)
    assert a.shape == splits.generated_size(1_000_000)


# --- statistics --------------------------------------------------------------------------------------------


def test_bootstrap_of_constants_is_the_constant() -> None:
    e = bootstrap_mean(np.full(12, 3.5), np.repeat([0, 1, 2], 4))
    assert e.value == e.lo == e.hi == 3.5
    e = bootstrap_mean(np.array([1.0] * 5 + [9.0] * 5), np.repeat([0, 1], 5))  # constant within each stratum
    assert math.isclose(e.lo, 5.0) and math.isclose(e.hi, 5.0) and e.value == 5.0


def test_bootstrap_covers_the_true_mean_in_most_repeats() -> None:
    rng = np.random.default_rng(1)
    strata = np.repeat([0, 1], 20)
    hits = 0
    for k in range(200):
        x = np.concatenate([rng.normal(10.0, 2.0, 20), rng.normal(20.0, 2.0, 20)])  # true mean 15
        e = bootstrap_mean(x, strata, reps=500, seed=k)
        hits += e.lo <= 15.0 <= e.hi
    assert hits >= 170  # nominal 95%: about 185-190 of 200


def test_bootstrap_is_seeded() -> None:
    x = np.random.default_rng(0).normal(size=30)
    assert bootstrap_mean(x, seed=3) == bootstrap_mean(x, seed=3)
    assert bootstrap_mean(x, seed=3) != bootstrap_mean(x, seed=4)


def test_iqm() -> None:
    assert iqm(np.array([1.0, 2.0, 3.0, 4.0])) == 2.5
    assert iqm(np.array([0.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 1000.0])) == 4.5
    assert iqm(np.array([7.0])) == 7.0


# --- ablations and identical episodes ------------------------------------------------------------------------


def test_ablation_actors() -> None:
    actor = NumpyActor([np.ones((16, 258)), np.ones((1, 16))], [np.ones(16), np.ones(1)], {"obs_size": 8})
    r = gen.random_like(actor, (0, 1))
    assert [w.shape for w in r.weights] == [(16, 258), (1, 16)] and r.meta == actor.meta
    assert np.abs(r.weights[0]).max() <= 1 / math.sqrt(258) and np.abs(r.weights[1]).max() <= 1 / 4
    assert not np.array_equal(r.weights[0], gen.random_like(actor, (1, 1)).weights[0])
    obs = np.random.default_rng(0).random((3, 258))
    assert np.allclose(gen.constant_like(actor, 1.2)(obs), 1.2)
    assert gen.rule_only(actor).meta["direction_weight"] == 0.0
    assert gen.constant_angles(0.5, 1, 4)[2] == pytest.approx(0.5 - math.pi)


@pytest.fixture(scope="module")
def protocol(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, list[gen.Episode]]:
    dirs = [toy_actors(tmp_path_factory.mktemp(f"seed{s}"), s) for s in range(2)]
    eps = gen.episodes([tiny(2_000_000, "test_a")], robots=(2, 4), seeds=1)
    search = gen.episodes([tiny(1_000_000, "val_a")], robots=(2,), seeds=1)
    toy = gen.learned("toy", dirs)
    methods = [gen.baseline("greedy"), gen.baseline("cost_function@untuned"), toy,
               *gen.ablations(toy, search, inits=2, grid=1)]
    return gen.evaluate(eps, methods, reps=200), eps


def test_runs_on_workers_equal_runs_in_one_process(protocol: tuple[dict, list[gen.Episode]]) -> None:
    """The protocol's runs spread over forked workers (the default) give what one process gives, in order."""
    eps = protocol[1]
    methods = [gen.baseline("greedy"), gen.baseline("cost_function@untuned")]
    seen: list[str] = []
    forked = gen.evaluate(eps, methods, reps=100, workers=2, progress=seen.append)
    alone = gen.evaluate(eps, methods, reps=100, workers=1)
    assert forked["runs"] == alone["runs"] and forked["summary"] == alone["summary"]
    assert len(seen) == len(forked["runs"]) == 2 * len(eps) and seen[0].startswith("greedy [-]")


@pytest.mark.slow
def test_ablations_give_all_three_rows_on_the_methods_episodes(protocol) -> None:
    result, eps = protocol
    kinds = {n: m for n, m in result["methods"].items() if m["of"] == "toy"}
    assert set(kinds) == {"toy/random-init", "toy/constant", "toy/rule-only"}
    assert len(result["methods"]["toy/random-init"]["units"]) == 2
    assert len(result["methods"]["toy/constant"]["search"]) == 2  # 1 angle x spread 0 and 1
    assert {v["ablation"] for v in result["verdicts"]} == set(kinds)
    s = result["summary"]["toy"]
    assert len(s["units"]) == 2 and s["runs"] == 2 * len(eps)
    assert s["units_median"] == pytest.approx(np.median(list(s["units"].values())))


def test_every_method_sees_identical_episodes(protocol) -> None:
    result, eps = protocol
    want = sorted((e.truth.name, e.robots, e.seed, tuple(map(tuple, e.starts))) for e in eps)
    hashes = {r["map_hash"] for r in result["runs"]}
    assert len(hashes) == 1
    for name, m in result["methods"].items():
        for unit in m["units"]:
            got = sorted((r["map"], r["robots"], r["seed"], tuple(map(tuple, r["starts"])))
                         for r in result["runs"] if r["method"] == name and r["unit"] == unit)
            assert got == want, (name, unit)


def test_markdown_and_files(protocol, tmp_path: Path) -> None:
    result, _ = protocol
    text = gen.write(tmp_path, result, "tiny", {})
    assert "| toy/rule-only |" in text and "learning" in text
    data = json.loads((tmp_path / "generalization.json").read_text())
    assert len(data["runs"]) == len(result["runs"]) and "lo" in data["summary"]["toy"]["d98"]
    assert (tmp_path / "generalization.png").read_bytes()[:4] == b"\x89PNG"


def test_per_robot_count_rows_and_ratio() -> None:
    """Units' medians and means per robot count, and the ratio to the least baseline at each count."""
    def run(method: str, unit: str, robots: int, d98: float, overlap: float) -> dict:
        return {"method": method, "unit": unit, "robots": robots, "d98": d98, "overlap": overlap}

    runs = [run("a", "-", 2, 100.0, 0.4), run("a", "-", 4, 80.0, 0.6), run("b", "-", 2, 120.0, 0.2),
            run("b", "-", 4, 60.0, 0.5)]
    runs += [run("l", u, n, d, 0.1) for u, d2, d4 in (("s0", 90.0, 50.0), ("s1", 70.0, 70.0), ("s2", 10.0, 30.0))
             for n, d in ((2, d2), (4, d4))]
    result = {"summary": dict.fromkeys("abl"), "runs": runs,
              "methods": {"a": {"kind": "baseline"}, "b": {"kind": "baseline"}, "l": {"kind": "learned"}}}
    per = gen.by_robots(result)
    assert per["l"][2] == {"d98": pytest.approx(170 / 3), "overlap": pytest.approx(0.1), "units_median": 70.0,
                           "units": 3}
    assert per["b"][4]["d98"] == 60.0 and per["b"][4]["units"] == 1
    ratios = {r["robots"]: r for r in gen.against_best_baseline(result)}
    assert ratios[2]["baseline"] == "a" and ratios[2]["ratio"] == pytest.approx(0.7)
    assert ratios[4]["baseline"] == "b" and ratios[4]["ratio"] == pytest.approx(50 / 60)
    text = "\n".join(gen.robot_lines(result))
    assert "| l | 56.7 (70.0) | 10.0% | 50.0 (50.0) | 10.0% |" in text and "| l | 4 | b | 0.833x |" in text


def test_parse_learned_expands_globs(tmp_path: Path) -> None:
    for s in (2, 1):
        (tmp_path / f"run-s{s}").mkdir()
    name, dirs = gen.parse_learned(f"mine={tmp_path}/run-s*")
    assert name == "mine" and dirs == [tmp_path / "run-s1", tmp_path / "run-s2"]
    with pytest.raises(ValueError):
        gen.parse_learned("no-equals-sign")


# --- tuned baselines ----------------------------------------------------------------------------------------


def test_policies_read_tuned_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "tuned.json"
    tuned.write({"cost_function": {"params": {"w_info": 0.5}}}, path)
    monkeypatch.setattr(tuned, "TUNED_FILE", path)
    assert make_policy("cost_function").w_info == 0.5
    assert make_policy("cost_function", untuned=True).w_info == 0.02
    assert make_policy("cost_function", w_info=0.1).w_info == 0.1
    assert "cost_function@untuned" in gen.default_methods()
    tuned.write({"cost_function": {"params": {"w_info": 0.5}, "adopted": False}}, path)  # lost on validation
    assert make_policy("cost_function").w_info == 0.02 and make_policy("cost_function@tuned").w_info == 0.5
    assert make_policy("cost_function@untuned").w_info == 0.02
    assert "cost_function@tuned" in gen.default_methods() and "cost_function@untuned" not in gen.default_methods()
    with pytest.raises(ValueError, match="tags"):
        make_policy("cost_function@best")


def test_shipped_tuned_values_say_how_they_were_found() -> None:
    """Every shipped entry names parameters its policy takes, its budget and training episodes only."""
    import inspect

    from agents.policies import POLICIES

    for name, entry in tuned.load().items():
        accepted = inspect.signature(POLICIES[name].__init__).parameters
        assert set(entry["params"]) <= set(accepted) and entry["budget"] >= 1 and entry["score"] <= 1.0
        for map_name, _, _ in entry["episodes"] + entry.get("confirm_episodes", []):
            named = map_name in splits.EXPLORE_BENCH["train"] + splits.BUNDLED["train"]
            assert named or splits.which_set(int(map_name[3:].split("_")[0])) == "train", map_name
        if entry["params"] != entry["untuned"]:
            assert make_policy(f"{name}@tuned").__dict__ != make_policy(name, untuned=True).__dict__
        assert make_policy(name).__dict__ == make_policy(f"{name}@{'tuned' if tuned.adopted(name) else 'untuned'}"
                                                         ).__dict__


def test_tune_baselines_tiny_budget_writes_what_policies_read(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("tune_baselines", ROOT / "scripts" / "tune_baselines.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path / "tuned.json"
    entries = mod.main(["--methods", "cost_function", "--budget", "2", "--episodes", "1", "--robots", "2",
                        "--side", "100", "--no-bench", "--write", "--tuned-file", str(path)])
    params = tuned.tuned_params("cost_function", path)
    assert params == entries["cost_function"]["params"] and set(params) == {"w_info", "w_prox", "sensor_range"}
    assert entries["cost_function"]["score"] <= 1.0  # the defaults are the first candidate
    assert all(splits.which_set(int(e[0][3:].split("_")[0])) == "train" for e in entries["cost_function"]["episodes"])


# --- the command line --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_generalization_on_a_folder(tmp_path: Path) -> None:
    maps = tmp_path / "maps"
    maps.mkdir()
    save_map(tiny(2_000_001, "mine"), maps / "mine.yaml")
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "eval", "--generalization", "--maps", str(maps),
                        "--methods", "greedy", "--seeds", "2", "--robots", "2", "--boot", "100", "--out", str(out)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "| greedy | 1 | 2 |" in p.stdout and (out / "generalization.md").exists()
    save_map(load_map(maps / "mine.yaml"), maps / "copy.yaml")
    save_map(splits.generated(3), maps / "train.yaml")
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "eval", "--generalization", "--maps", str(maps),
                        "--methods", "greedy", "--out", str(out)], capture_output=True, text=True, timeout=120,
                       cwd=ROOT)
    assert p.returncode != 0 and "train:gen3" in p.stderr


def test_learned_rows_take_scorer_folders_and_refuse_a_mix(tmp_path: Path) -> None:
    import torch

    from agents.candidates import N_FEATURES
    from agents.scorer import ScorerNet

    torch.manual_seed(0)
    ScorerNet(N_FEATURES, 8).to_numpy({"k_max": 12}).save(tmp_path / "s0" / "scorer.npz")
    m = gen.learned("mine", [tmp_path / "s0"])
    assert m.info["policy"] == "scorer" and type(m.units[str(tmp_path / "s0")](0, 2)).__name__ == "Scorer"
    actor_dir = gen.shipped("maddpg")[0]
    with pytest.raises(ValueError, match="mix"):
        gen.learned("mixed", [tmp_path / "s0", actor_dir])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="neither"):
        gen.learned("none", [tmp_path / "empty"])


def test_cli_generalization_on_the_validation_split(tmp_path: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "fleet.cli", "eval", "--generalization", "--split", "validation",
                        "--test-maps", "corridor", "--methods", "greedy", "--seeds", "1", "--robots", "2",
                        "--boot", "50", "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert "Validation maps of world.splits: corridor" in p.stdout and "| greedy | 1 | 1 |" in p.stdout


def toy_scorer(folder: Path, seed: int, prior: bool = True) -> Path:
    import torch

    from agents.candidates import N_FEATURES
    from agents.scorer import ScorerNet, cost_function_prior

    torch.manual_seed(seed)
    net = ScorerNet(N_FEATURES, 8, cost_function_prior() if prior else None)
    torch.nn.init.uniform_(net.p["s2_w"], -0.1, 0.1)  # a trained-looking correction to the prior
    net.to_numpy({"k_max": 6}).save(folder / "scorer.npz")
    return folder


def test_scorer_ablation_choosers(tmp_path: Path) -> None:
    from agents.scorer_numpy import NumpyScorer

    like = NumpyScorer.load(toy_scorer(tmp_path, 0) / "scorer.npz")
    rng = np.random.default_rng(0)
    feats = rng.random((6, like.n_features)).astype(np.float32)
    mask = np.array([True, True, True, False, False, False])
    assert gen.RankChoice(1, like).choose(feats, mask) == 1 and gen.RankChoice(5, like).choose(feats, mask) == 2
    assert gen.RankChoice(0, like).choose(feats, np.zeros(6, bool)) is None
    stays = NumpyScorer(like.p, dict(like.meta, stay_cost=50.0))  # the last row is the stay option: never a rank
    seven, with_stay = np.vstack([feats, feats[:1]]), np.array([True, True, True, False, False, False, True])
    assert gen.RankChoice(5, stays).choose(seven, with_stay) == 2
    assert gen.prior_only(stays).meta["stay_cost"] == 50.0  # rule-only keeps the stay option
    rule = gen.prior_only(like)  # the prior alone: scores are features @ prior
    np.testing.assert_allclose(rule(feats, mask)[:3], (feats @ like.prior)[:3], atol=1e-9)
    r = gen.random_scorer(like, (3,))
    assert r.meta["prior"] == like.meta["prior"] and not np.array_equal(r.p["e1_w"], like.p["e1_w"])
    assert np.abs(r.p["e1_w"]).max() <= 1 / math.sqrt(like.n_features) and np.abs(r.p["s2_w"]).max() <= 1 / 8 ** 0.5


@pytest.mark.slow
def test_scorer_ablations_give_all_three_rows(tmp_path: Path) -> None:
    dirs = [toy_scorer(tmp_path / f"s{s}", s) for s in range(2)]
    eps = gen.episodes([tiny(2_000_000, "test_a")], robots=(2,), seeds=1)
    search = gen.episodes([tiny(1_000_000, "val_a")], robots=(2,), seeds=1)
    toy = gen.learned("sc", dirs)
    rows = gen.ablations(toy, search, inits=2)
    assert [m.name for m in rows] == ["sc/random-init", "sc/constant", "sc/rule-only"]
    assert len(rows[0].units) == 2 and len(rows[1].info["search"]) == 4
    assert rows[1].info["rank"] == min(rows[1].info["search"], key=lambda s: s["mean_d98"])["rank"]
    result = gen.evaluate(eps, [toy, *rows], reps=100)
    assert {v["ablation"] for v in result["verdicts"]} == {m.name for m in rows}


def test_adopt_tuned_keeps_tuned_values_only_where_validation_agrees(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("adopt_tuned", ROOT / "scripts" / "adopt_tuned.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path / "tuned.json"
    tuned.write({"cost_function": {"params": {"w_info": 0.5}}, "mmpf": {"params": {"k_rep": 2.0}}}, path)
    result = {"runs": [{"map": "corridor"}, {"map": "gen1000001_297x327"}], "summary": {
                         "cost_function@tuned": {"d98": {"value": 10.0}, "runs": 3},
                         "cost_function@untuned": {"d98": {"value": 9.0}, "runs": 3},
                         "mmpf@tuned": {"d98": {"value": 8.0}, "runs": 3},
                         "mmpf@untuned": {"d98": {"value": 9.0}, "runs": 3}}}
    (tmp_path / "val.json").write_text(json.dumps(result))
    mod.main([str(tmp_path / "val.json"), "--tuned-file", str(path)])
    assert not tuned.adopted("cost_function", path) and tuned.adopted("mmpf", path)
    assert tuned.tuned_params("cost_function", path) == {"w_info": 0.5}  # kept for NAME@tuned
    for r in result["runs"]:
        r["map"] = "loop"  # a test map: refused
    (tmp_path / "test.json").write_text(json.dumps(result))
    with pytest.raises(SystemExit, match="validation"):
        mod.main([str(tmp_path / "test.json"), "--tuned-file", str(path)])


def test_merging_split_runs_gives_the_joint_result() -> None:
    eps = gen.episodes([tiny(2_000_000, "test_a")], robots=(2,), seeds=2)
    rows = [gen.baseline("greedy"), gen.baseline("cost_function@untuned")]
    both = gen.evaluate(eps, rows, reps=100)
    parts = [gen.evaluate(eps, [r], reps=100) for r in rows] + [gen.evaluate(eps, rows[:1], reps=100)]  # a repeat
    plain = json.loads(json.dumps(parts, default=lambda x: x.__dict__))
    merged = gen.merge(plain, reps=100)
    assert list(merged["summary"]) == ["greedy", "cost_function@untuned"] and len(merged["runs"]) == len(both["runs"])
    for name, s in both["summary"].items():
        assert merged["summary"][name]["d98"] == s["d98"] and merged["summary"][name]["overlap"] == s["overlap"]
    other = json.loads(json.dumps(gen.evaluate(eps[:1], rows[:1], reps=100), default=lambda x: x.__dict__))
    with pytest.raises(ValueError, match="other episodes"):
        gen.merge([plain[0], other])
