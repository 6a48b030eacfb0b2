"""Swapped instructions and the path bootstrap of vln-eval.

The donor rule on hand-built episode sets (no world needed), the paired path bootstrap of
`vln_policy.evaluation` on hand-built report rows, and tiny end-to-end vln-eval runs (the
3-room shipped house, a tiny random CLIP and policy, 2 decisions) with true, swapped and both
instructions, and their merge.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from helpers import HOUSE, copy_house, tiny_clip_config, tiny_policy, tiny_world
from hypothesis import given
from hypothesis import strategies as st

from hnr_taichi.clip import ClipEncoder, random_clip, save_clip
from vln_policy import evaluation
from vln_policy import metrics as vm
from vln_policy.agent import AgentConfig, LookaheadAgent
from vln_policy.cli import evaluate
from vln_policy.episodes import (
    Episode,
    Goal,
    SwapConfig,
    path_key,
    swap_instructions,
    swapped_episode,
    write_episodes,
)
from vln_policy.model import save_policy

# --------------------------------------------------------------------------------------------
# The donor rule
# --------------------------------------------------------------------------------------------


def _episode(eid: str, scene: str, traj: int, goal: tuple[float, float], text: str) -> Episode:
    return Episode(
        episode_id=eid,
        trajectory_id=traj,
        scene_id=scene,
        start_position=(0.0, 0.0, 0.0),
        start_yaw=0.0,
        goals=(Goal((goal[0], goal[1], 0.0)),),
        instruction_text=text,
        instruction_tokens=(traj, int(eid)),
    )


def _house_set() -> list[Episode]:
    """House "a": paths 1..5, 3 paraphrases each; goals of paths 1 and 2 are 1 m apart,
    path 3's exactly 4 m from path 1's. House "b": one path. House "c": two paths whose goals
    are 2 m apart. Trajectory ids repeat across houses (path 1 exists in a and b)."""
    goals = {1: (0.0, 0.0), 2: (1.0, 0.0), 3: (4.0, 0.0), 4: (10.0, 0.0), 5: (0.0, 12.0)}
    eps, k = [], 0
    for traj, g in goals.items():
        for para in range(3):
            k += 1
            eps.append(_episode(str(k), "a", traj, g, f"path {traj} of a, paraphrase {para}"))
    eps.append(_episode("100", "b", 1, (0.0, 0.0), "the only path of b"))
    eps.append(_episode("101", "c", 1, (0.0, 0.0), "path 1 of c"))
    eps.append(_episode("102", "c", 2, (2.0, 0.0), "path 2 of c"))
    return eps


def _check_rule(eps: list[Episode], swap, min_goal_distance: float) -> None:
    by_id = {e.episode_id: e for e in eps}
    assert set(swap.donors) | set(swap.skipped) == set(by_id)
    assert not set(swap.donors) & set(swap.skipped)
    for eid, donor_id in swap.donors.items():
        e, d = by_id[eid], by_id[donor_id]
        assert d.scene_id == e.scene_id  # the same house
        assert path_key(d) != path_key(e)  # never the episode's own path
        gap = np.linalg.norm(np.subtract(d.goal.position, e.goal.position))
        assert gap > min_goal_distance


def test_swap_respects_house_path_and_distance_and_is_deterministic():
    eps = _house_set()
    swap = swap_instructions(eps, SwapConfig(seed=3))
    _check_rule(eps, swap, 4.0)
    by_id = {e.episode_id: e for e in eps}
    # path 1's goal: path 2 at 1 m and path 3 at exactly 4 m are too near (strictly more)
    assert {by_id[swap.donors[e]].trajectory_id for e in ("1", "2", "3")} <= {4, 5}
    # the paraphrases of a path take the paraphrases of one donor path, in file order
    for first in ("1", "4", "7", "10", "13"):
        donors = [by_id[swap.donors[str(int(first) + i)]] for i in range(3)]
        assert len({path_key(d) for d in donors}) == 1
        assert [int(d.episode_id) for d in donors] == sorted(int(d.episode_id) for d in donors)
    assert "no other path" in swap.skipped["100"] and "'b'" in swap.skipped["100"]
    assert "more than 4 m" in swap.skipped["101"] and "more than 4 m" in swap.skipped["102"]
    # deterministic; independent of the order of the file and of the other houses
    assert swap_instructions(eps, SwapConfig(seed=3)) == swap
    reverse = swap_instructions(eps[::-1], SwapConfig(seed=3))
    donor_paths = {e: path_key(by_id[d]) for e, d in swap.donors.items()}
    assert {e: path_key(by_id[d]) for e, d in reverse.donors.items()} == donor_paths
    only_a = swap_instructions([e for e in eps if e.scene_id == "a"], SwapConfig(seed=3))
    assert only_a.donors == swap.donors
    # the seed matters: path 1 has two eligible donor paths
    chosen = {
        by_id[swap_instructions(eps, SwapConfig(seed=s)).donors["1"]].trajectory_id
        for s in range(12)
    }
    assert chosen == {4, 5}


def test_swap_distance_option_and_record():
    eps = _house_set()
    near = swap_instructions(eps, SwapConfig(min_goal_distance=0.5))
    _check_rule(eps, near, 0.5)
    assert "101" in near.donors  # 2 m apart in house c: allowed at 0.5 m
    far = swap_instructions(eps, SwapConfig(min_goal_distance=50.0))
    assert far.donors == {} and len(far.skipped) == len(eps)
    rec = near.restricted(["1", "100", "nope"]).as_dict()
    assert rec["donors"] == {"1": near.donors["1"]} and set(rec["skipped"]) == {"100"}
    assert rec["distance"] == "euclidean" and rec["min_goal_distance_m"] == 0.5
    json.dumps(rec)  # serialisable


@given(
    st.lists(
        st.tuples(
            st.integers(0, 2),  # house
            st.integers(0, 5),  # path
            st.floats(-20, 20),
            st.floats(-20, 20),
        ),
        min_size=1,
        max_size=30,
    ),
    st.integers(0, 3),
    st.floats(0, 10),
)
def test_swap_rule_holds_on_random_sets(spec, seed, distance):
    goals: dict[tuple[int, int], tuple[float, float]] = {}
    eps = []
    for k, (house, traj, x, y) in enumerate(spec):
        g = goals.setdefault((house, traj), (x, y))  # one goal per path
        eps.append(_episode(str(k), f"h{house}", traj, g, f"text {k}"))
    swap = swap_instructions(eps, SwapConfig(seed=seed, min_goal_distance=distance))
    _check_rule(eps, swap, distance)
    # a path is skipped only when no other path of its house is far enough
    for eid in swap.skipped:
        e = eps[int(eid)]
        for o in eps:
            if o.scene_id == e.scene_id and path_key(o) != path_key(e):
                assert np.linalg.norm(np.subtract(o.goal.position, e.goal.position)) <= distance


def test_swapped_episode_keeps_the_route():
    a, b = _house_set()[0], _house_set()[9]
    s = swapped_episode(a, b)
    assert s.instruction_text == b.instruction_text and s.instruction_tokens == b.instruction_tokens
    assert (s.episode_id, s.goals, s.start_position, s.trajectory_id) == (
        a.episode_id,
        a.goals,
        a.start_position,
        a.trajectory_id,
    )
    with pytest.raises(ValueError, match="donor: expected an episode of another path"):
        swapped_episode(a, _house_set()[1])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"seed": -1}, "seed: expected an int >= 0, got -1"),
        ({"seed": True}, "seed: expected an int"),
        ({"min_goal_distance": -1.0}, "min_goal_distance: expected a finite number >= 0"),
        ({"min_goal_distance": math.nan}, "min_goal_distance: .* got nan"),
    ],
)
def test_swap_config_errors_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SwapConfig(**kwargs)


# --------------------------------------------------------------------------------------------
# The paired path bootstrap over report rows
# --------------------------------------------------------------------------------------------


def _row(name: str, sr: list[float], instructions: str = "true", per_path: int = 3) -> dict:
    episodes = []
    for k, v in enumerate(sr):
        rec = dict.fromkeys(vm.METRIC_NAMES, 0.0)
        rec.update(sr=v, osr=v, spl=v, episode_id=str(k))
        rec.update(scene_id="h", trajectory_id=k // per_path)
        episodes.append(rec)
    return {"name": name, "instructions": instructions, "episodes": episodes}


def test_paired_difference_resamples_the_same_paths_in_both():
    n_paths = 30
    base = _row("x", [0.0] * (3 * n_paths))
    # every path: one paraphrase succeeds, two fail -> every path's mean difference is 1/3
    other = _row("x (swapped instructions)", [1.0, 0.0, 0.0] * n_paths, "swapped")
    (d,) = evaluation.instruction_differences([base, other], n_bootstrap=500)
    assert (d["name"], d["baseline"]) == ("x (swapped instructions)", "x")
    assert d["bootstrap_unit"] == "path" and d["n_paths"] == n_paths and d["n"] == 3 * n_paths
    assert d["mean"]["sr"] == pytest.approx(1 / 3)
    lo, hi = d["ci"]["sr"]
    assert lo == pytest.approx(1 / 3, abs=1e-12) and hi == pytest.approx(1 / 3, abs=1e-12)
    # the episode bootstrap of the same differences is not degenerate
    diff = np.array([1.0, 0.0, 0.0] * n_paths)
    elo, ehi = vm.bootstrap_ci(diff, 500, rng=np.random.default_rng(0))
    assert ehi - elo > 0.1
    # = the path bootstrap of the per-episode differences (same generator, same draws)
    rng = np.random.default_rng(1)
    varied = _row("y", list(rng.integers(0, 2, 3 * n_paths).astype(float)))
    (d2,) = evaluation.paired_differences([base, varied], n_bootstrap=300)
    paths = [k // 3 for k in range(3 * n_paths)]
    sr = np.array([e["sr"] for e in varied["episodes"]])
    expect = vm.bootstrap_ci(sr, 300, rng=np.random.default_rng(0), clusters=paths)
    np.testing.assert_allclose(d2["ci"]["sr"], expect, rtol=0, atol=1e-12)


def test_differences_pair_by_instructions_and_order_rows():
    rows = [
        _row("a", [1.0, 0.0, 1.0]),
        _row("b", [0.0, 0.0, 1.0]),
        _row("b (swapped instructions)", [0.0, 0.0, 0.0], "swapped"),
        _row("a (swapped instructions)", [1.0, 0.0, 0.0], "swapped"),
    ]
    names = [r["name"] for r in evaluation.display_order(rows)]
    assert names == ["a", "a (swapped instructions)", "b", "b (swapped instructions)"]
    paired = evaluation.paired_differences(rows, n_bootstrap=50)
    assert [(d["name"], d["baseline"]) for d in paired] == [
        ("b", "a"),
        ("a (swapped instructions)", "b (swapped instructions)"),
    ]
    instr = evaluation.instruction_differences(rows, n_bootstrap=50)
    assert [(d["baseline"], round(d["mean"]["sr"], 6)) for d in instr] == [
        ("b", round(-1 / 3, 6)),
        ("a", round(-1 / 3, 6)),
    ]
    table = evaluation.instruction_table(instr)
    assert "swapped - true instructions" in table and "| a | 3 | 1 |" in table


# --------------------------------------------------------------------------------------------
# vln-eval end to end (tiny)
# --------------------------------------------------------------------------------------------


def _tiny_swap_episodes(world) -> list[Episode]:
    """Two paths in the tiny house, two paraphrases each, goals more than 4.5 m apart, plus a
    path alone in a house that does not exist (no donor; cannot start with true instructions)."""
    rng = np.random.default_rng(5)
    pairs: list[tuple[np.ndarray, np.ndarray]] = []
    while len(pairs) < 2:
        a, b = world.sample_navigable_point(rng, 2)
        if not 3.0 <= world.geodesic_distance(a, b) <= 8.0:
            continue
        if pairs and np.linalg.norm(b - pairs[0][1]) <= 4.5:
            continue
        pairs.append((a, b))
    texts = [
        ("walk past the table and stop next to the red sofa", "go by the table to the red sofa"),
        ("leave the kitchen and wait by the blue bed", "exit the kitchen, stop at the blue bed"),
    ]
    eps = []
    for traj, ((a, b), paraphrases) in enumerate(zip(pairs, texts, strict=True)):
        for text in paraphrases:
            eps.append(
                Episode(
                    episode_id=str(len(eps)),
                    trajectory_id=traj,
                    scene_id=HOUSE,
                    start_position=tuple(a),
                    start_yaw=0.5,
                    goals=(Goal(tuple(b), 3.0),),
                    instruction_text=text,
                    reference_path=(tuple(a), tuple(b)),
                )
            )
    lonely = dataclasses.replace(eps[0], episode_id="lonely", scene_id="lonely_house")
    return [*eps, lonely]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("vln_swap")
    eps = _tiny_swap_episodes(tiny_world())
    write_episodes(root / "eps.json.gz", eps)
    loaded = random_clip(tiny_clip_config(), seed=0)
    save_clip(root / "clip.pt", loaded.model, loaded.config)
    agent = dataclasses.asdict(AgentConfig(variant="single_view", waypoint_source="occupancy"))
    meta = {"agent": agent, "clip": str(root / "clip.pt"), "iteration": 0}
    save_policy(root / "policy.pt", tiny_policy(ClipEncoder(loaded)), meta)
    common = [
        "--episodes",
        str(root / "eps.json.gz"),
        "--houses-dir",
        str(copy_house(root / "houses")),
        "--policy",
        str(root / "policy.pt"),
        "--waypoints",
        str(root / "missing_waypoints.pt"),
        "--max-decisions",
        "2",
        "--variants",
        "single_view",
        "--quiet",
        "--n-bootstrap",
        "50",
    ]
    return {"root": root, "common": common, "episodes": {e.episode_id: e for e in eps}}


@pytest.fixture(scope="module")
def runs(tiny, tmp_path_factory) -> dict:
    """A true run, a swapped run (the instruction each episode was given recorded), a run of
    both; each exit code and results.json."""
    out = tmp_path_factory.mktemp("vln_swap_runs")
    seen: dict[str, dict[str, str]] = {}
    real_run = LookaheadAgent.run

    def run(self, envs):
        for e in envs:
            seen.setdefault(mode, {})[e.episode.episode_id] = e.episode.instruction_text
        return real_run(self, envs)

    result = {"seen": seen, "out": out}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LookaheadAgent, "run", run)
        for mode in ("true", "swapped", "both"):
            argv = [*tiny["common"], "--instructions", mode, "--out", str(out / mode)]
            result[mode] = evaluate.main(argv)
    for mode in ("true", "swapped", "both"):
        result[mode + "_report"] = json.loads((out / mode / "results.json").read_text())
    return result


def test_swapped_run_records_the_swap(tiny, runs):
    assert runs["swapped"] == 0
    rep = runs["swapped_report"]
    assert rep["instructions"] == "swapped" and rep["bootstrap_unit"] == "path"
    (row,) = rep["configurations"]
    assert row["name"] == "single-view candidates (no lookahead) (swapped instructions)"
    assert row["instructions"] == "swapped"
    swap = row["instruction_swap"]
    assert swap["donors"] == {"0": "2", "1": "3", "2": "0", "3": "1"}
    assert "lonely" in swap["skipped"] and "no other path" in swap["skipped"]["lonely"]
    eps = tiny["episodes"]
    for eid, donor in swap["donors"].items():  # the agent was given the donor's instruction
        assert runs["seen"]["swapped"][eid] == eps[donor].instruction_text
    assert runs["seen"]["true"] == {k: eps[k].instruction_text for k in "0123"}
    summary = row["summary"]
    assert summary["bootstrap_unit"] == "path" and summary["n_paths"] == 2
    assert summary["n_valid"] == 4
    skipped = {f["episode_id"]: f["reason"] for f in summary["excluded"]}
    assert set(skipped) == {"lonely"} and skipped["lonely"].startswith("no donor instruction")
    ran = {e["episode_id"]: e for e in row["episodes"]}
    assert {k: e["instruction_from"] for k, e in ran.items()} == swap["donors"]
    assert {e["trajectory_id"] for e in ran.values()} == {0, 1}
    md = (runs["out"] / "swapped" / "results.md").read_text()
    assert "(swapped instructions)" in md and "paths resampled" in md and "1 skipped" in md
    # the true run: its own instructions; the lonely episode cannot start (no such house)
    (true_row,) = runs["true_report"]["configurations"]
    assert runs["true"] == 0 and true_row["instructions"] == "true"
    assert "instruction_swap" not in true_row
    assert (
        "cannot start"
        in {f["episode_id"]: f["reason"] for f in true_row["summary"]["excluded"]}["lonely"]
    )


def test_both_run_pairs_swapped_with_true(runs):
    assert runs["both"] == 0
    rep = runs["both_report"]
    names = [r["name"] for r in rep["configurations"]]
    assert names == [
        "single-view candidates (no lookahead)",
        "single-view candidates (no lookahead) (swapped instructions)",
    ]
    assert rep["paired_differences"] == []  # one configuration per instruction mode
    (d,) = rep["instruction_differences"]
    assert d["n"] == 4 and d["n_paths"] == 2 and d["bootstrap_unit"] == "path"
    # the rows equal the separate runs (deterministic rollouts)
    for k, mode in enumerate(("true", "swapped")):
        (alone,) = runs[mode + "_report"]["configurations"]
        assert rep["configurations"][k]["episodes"] == alone["episodes"]
        assert rep["configurations"][k]["summary"] == alone["summary"]


def test_merge_shows_true_and_swapped_rows_with_their_difference(runs, capsys):
    out = runs["out"]
    merged = out / "merged"
    argv = ["--merge", str(out / "true"), str(out / "swapped"), "--out", str(merged)]
    assert evaluate.main([*argv, "--n-bootstrap", "50"]) == 0
    rep = json.loads((merged / "results.json").read_text())
    assert rep["instructions"] == "both" and rep["bootstrap_unit"] == "path"
    assert [r["instructions"] for r in rep["configurations"]] == ["true", "swapped"]
    (d,) = rep["instruction_differences"]
    assert d == runs["both_report"]["instruction_differences"][0]
    swapped_row = rep["configurations"][1]
    assert swapped_row["instruction_swap"]["donors"] == {"0": "2", "1": "3", "2": "0", "3": "1"}
    md = (merged / "results.md").read_text()
    lines = md.splitlines()
    true_line = next(
        k for k, ln in enumerate(lines) if ln.startswith("| single-view") and "|" in ln
    )
    assert "(swapped instructions)" in lines[true_line + 1]  # side by side
    assert "swapped - true instructions" in md
    assert "swapped - true instructions" in capsys.readouterr().out


def test_shards_of_a_swapped_run_merge_into_the_whole(tiny, runs, tmp_path):
    for i in range(2):
        argv = [*tiny["common"], "--instructions", "swapped", "--shard", f"{i}/2"]
        assert evaluate.main([*argv, "--out", str(tmp_path / f"s{i}")]) == 0
    argv = ["--merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")]
    assert evaluate.main([*argv, "--n-bootstrap", "50"]) == 0
    (row,) = json.loads((tmp_path / "m" / "results.json").read_text())["configurations"]
    (whole,) = runs["swapped_report"]["configurations"]
    assert row["n_shards"] == 2
    assert row["instruction_swap"]["donors"] == whole["instruction_swap"]["donors"]
    assert row["instruction_swap"]["skipped"] == whole["instruction_swap"]["skipped"]
    a, b = row["summary"], whole["summary"]
    assert (a["n_valid"], a["n_paths"], a["bootstrap_unit"]) == (4, 2, "path")
    assert a["excluded"] == b["excluded"] and a["n_paths"] == b["n_paths"]
    for k in a["mean"]:  # the same episodes: the same means and the same path draws
        assert a["mean"][k] == pytest.approx(b["mean"][k], abs=1e-12)
        np.testing.assert_allclose(a["ci"][k], b["ci"][k], rtol=0, atol=1e-12)


def test_merge_of_an_old_report_takes_paths_from_the_episode_file(runs, tmp_path):
    rep = json.loads(json.dumps(runs["true_report"]))
    for r in rep["configurations"]:  # as written before the path bootstrap
        for e in r["episodes"]:
            del e["scene_id"], e["trajectory_id"]
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "results.json").write_text(json.dumps(rep))
    argv = ["--merge", str(tmp_path / "old"), "--out", str(tmp_path / "m"), "--n-bootstrap", "50"]
    assert evaluate.main(argv) == 0
    (row,) = json.loads((tmp_path / "m" / "results.json").read_text())["configurations"]
    assert row["summary"]["bootstrap_unit"] == "path" and row["summary"]["n_paths"] == 2
    assert row["summary"] == runs["true_report"]["configurations"][0]["summary"]


@pytest.mark.parametrize(
    ("extra", "option", "expected"),
    [
        (["--instructions", "shuffled"], "--instructions", "invalid choice 'shuffled'"),
        (["--instructions", "swapped", "--swap-min-goal-distance", "-1"], "", ">= 0"),
        (["--instructions", "both", "--swap-min-goal-distance", "nan"], "", "got nan"),
        (["--instructions", "swapped", "--swap-seed", "-2"], "", "got -2"),
        (["--n-bootstrap", "0"], "--n-bootstrap", "got 0"),
    ],
)
def test_bad_option_values_name_the_option(tiny, tmp_path, capsys, extra, option, expected):
    argv = [*tiny["common"], *extra, "--out", str(tmp_path)]
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err
    name = option or next(a for a in extra if a.startswith("--swap"))
    assert name in err and expected in err, err
    if "shuffled" not in extra:  # the settings' own checks: one line (tyro's choices: a box)
        (line,) = err.strip().splitlines()
        assert line.startswith("vln-eval: error: "), err
    assert not (tmp_path / "results.json").exists()
