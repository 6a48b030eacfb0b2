"""``vln-eval --merge ... --pool-seeds``: rows of several training seeds pooled per episode.

Hand-built ``results.json`` folders (no world, no model): the pooled means, the episodes a seed
did not complete, the paired and instruction differences on the pooled rows, the errors, the
report without ``--pool-seeds`` unchanged, and the command line end to end.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vln_policy import evaluation
from vln_policy import metrics as vm
from vln_policy.cli import evaluate

SWAP = evaluation.SWAP_SUFFIX
N_EPISODES = 12  # 4 paths of 3 paraphrases
N_BOOT = 50


def _record(eid: int, sr: float, spl: float) -> dict:
    rec = {"episode_id": str(eid), "scene_id": "h", "trajectory_id": eid // 3}
    rec.update(dict.fromkeys(vm.METRIC_NAMES, 0.0))
    rec.update(sr=sr, osr=sr, spl=spl, sdtw=spl, ndtw=0.5, tl=4.0 + eid, ne=2.0 + sr)
    rec.update(n_decisions=5, n_actions=9)
    return rec


def _row(
    name: str,
    seed: int,
    instructions: str = "true",
    failed: tuple[int, ...] = (),
    swap_seed: int = 0,
    n_decisions: int = 60,
    seconds_per_step: float = 0.1,
) -> dict:
    """A row of ``name`` whose outcomes depend on ``seed``; episodes in ``failed`` raised."""
    rng = np.random.default_rng(seed + 100 * (instructions == "swapped"))
    sr = rng.integers(0, 2, N_EPISODES).astype(float)
    spl = sr * rng.uniform(0.3, 1.0, N_EPISODES)
    episodes = [_record(k, sr[k], spl[k]) for k in range(N_EPISODES) if k not in failed]
    excluded = [{"episode_id": str(k), "reason": "RuntimeError: boom"} for k in failed]
    row = {
        "name": name,
        "variant": "single_view",
        "candidate_only": False,
        "instructions": instructions,
        "policy": f"ckpt_{name}.pt",
        "notes": [f"checkpoint of {name}"],
        "summary": {"excluded": excluded},  # recomputed by the merge
        "seconds_per_step": seconds_per_step,
        "n_decisions": n_decisions,
        "episodes": episodes,
    }
    if instructions == "swapped":
        row["instruction_swap"] = {
            "seed": swap_seed,
            "min_goal_distance_m": 5.0,
            "donors": {str(k): str((k + 3) % N_EPISODES) for k in range(N_EPISODES)},
            "skipped": {},
        }
    return row


def _run_folder(root: Path, name: str, rows: list[dict]) -> Path:
    folder = root / name
    folder.mkdir()
    report = {
        "episodes_file": "eps.json.gz",
        "n_episodes": N_EPISODES,
        "n_selected": N_EPISODES,
        "shard": None,
        "notes": [],
        "configurations": rows,
        "seconds": 1.0,
    }
    (folder / "results.json").write_text(json.dumps(report))
    return folder


def _seed_runs(root: Path, failed_s1: tuple[int, ...] = ()) -> list[Path]:
    """A baseline without seeds, then "sv" and "gt" with seeds 0-2, true and swapped."""
    folders = [_run_folder(root, "base", [_row("base", 7)])]
    for config in ("sv", "gt"):
        for s in range(3):
            failed = failed_s1 if (config, s) == ("sv", 1) else ()
            label = f"{config} s{s}"
            rows = [
                _row(label, s + 10 * (config == "gt"), failed=failed, n_decisions=60 + s),
                _row(label + SWAP, s + 10 * (config == "gt"), "swapped", seconds_per_step=0.2),
            ]
            folders.append(_run_folder(root, f"eval_{config}_s{s}", rows))
    return folders


def _by_name(report: dict) -> dict[str, dict]:
    return {r["name"]: r for r in report["configurations"]}


def _done(row: dict) -> dict[str, dict]:
    return {e["episode_id"]: e for e in row["episodes"] if "sr" in e}


# --------------------------------------------------------------------------------------------
# Pooled rows
# --------------------------------------------------------------------------------------------


def test_pooled_rows_are_the_seeds_mean_per_episode(tmp_path):
    rep = evaluation.merge_reports(_seed_runs(tmp_path), N_BOOT, pool_seeds=True)
    rows = _by_name(rep)
    names = [r["name"] for r in rep["configurations"]]
    per_seed = ["base"] + [
        f"{c} s{s}{m}" for c in ("sv", "gt") for s in range(3) for m in ("", SWAP)
    ]
    pooled = ["sv (seeds 0, 1, 2)", f"sv (seeds 0, 1, 2){SWAP}"]
    pooled += ["gt (seeds 0, 1, 2)", f"gt (seeds 0, 1, 2){SWAP}"]
    assert names == per_seed + pooled  # the per-seed rows, then the pooled ones
    row = rows["sv (seeds 0, 1, 2)"]
    assert row["pooled_from"] == ["sv s0", "sv s1", "sv s2"] and row["seeds"] == [0, 1, 2]
    assert row["instructions"] == "true" and rows[pooled[1]]["instructions"] == "swapped"
    members = [_done(rows[f"sv s{s}"]) for s in range(3)]
    for e in row["episodes"]:
        for k in vm.METRIC_NAMES:
            expect = np.mean([m[e["episode_id"]][k] for m in members])
            assert e[k] == pytest.approx(expect, abs=1e-12)
        assert (e["scene_id"], e["trajectory_id"]) == ("h", int(e["episode_id"]) // 3)
    assert {e["sr"] for e in row["episodes"]} <= {0.0, 1 / 3, 2 / 3, 1.0}
    s = row["summary"]
    assert (s["n_valid"], s["n_episodes"], s["excluded"]) == (N_EPISODES, N_EPISODES, [])
    assert (s["bootstrap_unit"], s["n_paths"], s["n_bootstrap"]) == ("path", 4, N_BOOT)
    for k in vm.METRIC_NAMES:  # the mean of the seed means (all seeds ran every episode)
        expect = np.mean([rows[f"sv s{i}"]["summary"]["mean"][k] for i in range(3)])
        assert s["mean"][k] == pytest.approx(expect, abs=1e-12)
        lo, hi = s["ci"][k]
        assert lo <= s["mean"][k] + 1e-12 and s["mean"][k] <= hi + 1e-12
    # the path bootstrap of the pooled records, as vm.aggregate draws it
    table = np.array([[e[k] for k in vm.METRIC_NAMES] for e in row["episodes"]])
    clusters = [e["trajectory_id"] for e in row["episodes"]]
    ci = vm.bootstrap_ci(table, N_BOOT, rng=np.random.default_rng(0), clusters=clusters)
    np.testing.assert_allclose([s["ci"][k] for k in vm.METRIC_NAMES], ci, rtol=0, atol=1e-12)
    # decision-weighted seconds per step, summed decisions
    assert row["n_decisions"] == 60 + 61 + 62
    assert row["seconds_per_step"] == pytest.approx(0.1)
    assert any("mean of seeds 0, 1, 2" in n and "resampl" in n for n in row["notes"])
    swapped = rows[pooled[1]]
    assert swapped["instruction_swap"]["seed"] == 0
    assert swapped["instruction_swap"]["min_goal_distance_m"] == 5.0
    assert len(swapped["instruction_swap"]["donors"]) == N_EPISODES


def test_pooled_summary_of_identical_seeds_is_the_seed_summary(tmp_path):
    """Seeds with the same outcomes: the pooled summary is `vm.aggregate`'s of one seed."""
    folders = [_run_folder(tmp_path, f"r{s}", [_row(f"x s{s}", 3)]) for s in range(2)]
    rows = _by_name(evaluation.merge_reports(folders, N_BOOT, pool_seeds=True))
    pooled, alone = rows["x (seeds 0, 1)"]["summary"], rows["x s0"]["summary"]
    assert pooled.keys() == alone.keys()
    for key in ("n_episodes", "n_valid", "excluded", "bootstrap_unit", "n_paths", "confidence"):
        assert pooled[key] == alone[key]
    for k in vm.METRIC_NAMES:
        assert pooled["mean"][k] == pytest.approx(alone["mean"][k], abs=1e-12)
        np.testing.assert_allclose(pooled["ci"][k], alone["ci"][k], rtol=0, atol=1e-12)


def test_an_episode_one_seed_failed_is_excluded_and_counted(tmp_path):
    rep = evaluation.merge_reports(_seed_runs(tmp_path, failed_s1=(4,)), N_BOOT, pool_seeds=True)
    rows = _by_name(rep)
    row = rows["sv (seeds 0, 1, 2)"]
    assert "4" not in _done(row) and len(row["episodes"]) == N_EPISODES - 1
    s = row["summary"]
    assert (s["n_valid"], s["n_episodes"]) == (N_EPISODES - 1, N_EPISODES)
    (f,) = s["excluded"]
    assert f["episode_id"] == "4" and "seed 1" in f["reason"] and "boom" in f["reason"]
    assert any(
        n.startswith("1 episodes excluded, not completed by every seed") for n in row["notes"]
    )
    members = [_done(rows[f"sv s{i}"]) for i in range(3)]
    common = [k for k in members[0] if all(k in m for m in members)]
    assert len(common) == N_EPISODES - 1
    expect = np.mean([np.mean([m[k]["spl"] for m in members]) for k in common])
    assert s["mean"]["spl"] == pytest.approx(expect, abs=1e-12)
    # the swapped seeds all ran it: their pooled row keeps it
    assert rows[f"sv (seeds 0, 1, 2){SWAP}"]["summary"]["n_valid"] == N_EPISODES
    md_rows = rows[f"sv (seeds 0, 1, 2){SWAP}"]["instruction_swap"]["donors"]
    assert len(md_rows) == N_EPISODES


def test_differences_use_the_pooled_rows(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    # the baseline without seeds merged last: the first pooled true row is the paired baseline
    folders = _seed_runs(tmp_path, failed_s1=(4,))
    folders = folders[1:] + folders[:1]
    rep = evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    assert rep["difference_rows"] == [
        "sv (seeds 0, 1, 2)",
        f"sv (seeds 0, 1, 2){SWAP}",
        "gt (seeds 0, 1, 2)",
        f"gt (seeds 0, 1, 2){SWAP}",
        "base",
    ]
    evaluation.write_report(out, rep, "eps.json.gz", N_BOOT)
    rows = _by_name(rep)
    paired = rep["paired_differences"]
    assert [(d["name"], d["baseline"]) for d in paired] == [
        ("gt (seeds 0, 1, 2)", "sv (seeds 0, 1, 2)"),
        ("base", "sv (seeds 0, 1, 2)"),
        (f"gt (seeds 0, 1, 2){SWAP}", f"sv (seeds 0, 1, 2){SWAP}"),
    ]
    d = paired[0]
    sv, gt = _done(rows["sv (seeds 0, 1, 2)"]), _done(rows["gt (seeds 0, 1, 2)"])
    common = [k for k in sv if k in gt]
    assert d["n"] == len(common) == N_EPISODES - 1 and d["n_paths"] == 4
    for m in evaluation.PAIRED_METRICS:
        expect = np.mean([gt[k][m] for k in common]) - np.mean([sv[k][m] for k in common])
        assert d["mean"][m] == pytest.approx(expect, abs=1e-12)
    instr = rep["instruction_differences"]
    assert [(d["name"], d["baseline"]) for d in instr] == [
        (f"sv (seeds 0, 1, 2){SWAP}", "sv (seeds 0, 1, 2)"),
        (f"gt (seeds 0, 1, 2){SWAP}", "gt (seeds 0, 1, 2)"),
    ]
    assert instr[0]["n"] == N_EPISODES - 1
    md = (out / "results.md").read_text()
    main_table, diffs = md.split("Paired differences", 1)
    diffs = diffs.split("\n- ", 1)[0]  # the tables, not the rows' notes below them
    assert "| sv s0 |" in main_table and "| sv (seeds 0, 1, 2) |" in main_table
    assert "| sv s0 |" not in diffs and "sv s0 (swapped" not in diffs
    assert "| gt (seeds 0, 1, 2) |" in diffs and "| sv (seeds 0, 1, 2) |" in diffs
    assert "pool the training seeds" in md
    written = json.loads((out / "results.json").read_text())
    assert written["paired_differences"] == paired
    assert written["difference_rows"] == rep["difference_rows"]


def test_without_pool_seeds_the_report_is_unchanged(tmp_path, capsys):
    folders = _seed_runs(tmp_path)
    plain = evaluation.merge_reports(folders, N_BOOT)
    assert plain == evaluation.merge_reports(folders, N_BOOT, pool_seeds=False)
    assert "difference_rows" not in plain
    pooled = evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    n = len(plain["configurations"])
    assert pooled["configurations"][:n] == plain["configurations"]  # the same per-seed rows
    assert all("seeds" not in r for r in plain["configurations"])
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    evaluation.write_report(a, plain, "eps.json.gz", N_BOOT)
    written = json.loads((a / "results.json").read_text())
    rows = written["configurations"]
    assert written["paired_differences"] == evaluation.paired_differences(rows, N_BOOT)
    assert written["instruction_differences"] == evaluation.instruction_differences(rows, N_BOOT)
    assert [d["baseline"] for d in written["paired_differences"]][0] == "base"
    # the same report through the command line, byte for byte
    argv = ["--merge", *map(str, folders), "--out", str(b), "--n-bootstrap", str(N_BOOT)]
    assert evaluate.main(argv) == 0
    for name in ("results.json", "results.md"):
        assert (a / name).read_bytes() == (b / name).read_bytes()
    assert "pool the training seeds" not in (a / "results.md").read_text()


def test_lone_seed_and_mismatched_seed_sets_are_noted(tmp_path):
    folders = [
        _run_folder(tmp_path, "a", [_row("x s0", 0), _row("x s0" + SWAP, 0, "swapped")]),
        _run_folder(tmp_path, "b", [_row("x s1", 1)]),
        _run_folder(tmp_path, "c", [_row("y s3", 2)]),
    ]
    rep = evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    assert [r["name"] for r in rep["configurations"]][-1] == "x (seeds 0, 1)"
    assert rep["difference_rows"] == ["x (seeds 0, 1)", "x s0" + SWAP, "y s3"]
    notes = " ".join(rep["notes"])
    assert "'y s3' is the only seed of 'y'" in notes
    assert "'x s0 (swapped instructions)' is the only seed of 'x'" in notes


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


def test_duplicate_seed_is_an_error(tmp_path):
    folders = [_run_folder(tmp_path, f"r{k}", [_row("sv s1", k)]) for k in range(2)]
    with pytest.raises(ValueError, match="--pool-seeds: .*seed 1 2 times") as info:
        evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    assert "\n" not in str(info.value)
    evaluation.merge_reports(folders, N_BOOT)  # fine without pooling: two rows


def test_mismatched_swap_settings_are_an_error(tmp_path):
    folders = [
        _run_folder(tmp_path, f"r{s}", [_row(f"sv s{s}{SWAP}", s, "swapped", swap_seed=s)])
        for s in range(2)
    ]
    with pytest.raises(ValueError, match="--pool-seeds: .*different instruction swaps") as info:
        evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    assert "\n" not in str(info.value)


def test_bad_pool_inputs_give_one_line_errors(tmp_path, capsys):
    out = tmp_path / "out"
    assert evaluate.main(["--pool-seeds", "--out", str(out)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("vln-eval: error: --pool-seeds:") and "--merge" in line
    with pytest.raises(ValueError, match="^--pool-seeds: expected --merge"):
        evaluate.EvalConfig(pool_seeds=True)
    folders = [_run_folder(tmp_path, f"r{k}", [_row("sv s0", k)]) for k in range(2)]
    argv = ["--merge", *map(str, folders), "--pool-seeds", "--out", str(out)]
    assert evaluate.main(argv) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("vln-eval: error: --pool-seeds:") and "seed 0" in line
    assert not (out / "results.json").exists()


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def test_pool_seeds_from_the_command_line(tmp_path, capsys):
    folders = _seed_runs(tmp_path, failed_s1=(0,))
    out = tmp_path / "eval_pooled"
    argv = ["--merge", *map(str, folders), "--pool-seeds", "--out", str(out)]
    assert evaluate.main([*argv, "--n-bootstrap", str(N_BOOT)]) == 0
    rep = json.loads((out / "results.json").read_text())
    assert rep == json.loads(json.dumps(_expected_report(folders, out)))
    assert rep["paired_differences"][0]["baseline"] == "sv (seeds 0, 1, 2)"
    assert (out / "results.md").is_file() and (out / "results.png").is_file()
    printed = capsys.readouterr().out
    assert "gt (seeds 0, 1, 2)" in printed and "swapped - true instructions" in printed


def _expected_report(folders: list[Path], out: Path) -> dict:
    """The report `merge_reports` and `write_report` give for ``folders`` (written aside)."""
    rep = evaluation.merge_reports(folders, N_BOOT, pool_seeds=True)
    aside = out.parent / (out.name + "_aside")
    aside.mkdir()
    evaluation.write_report(aside, rep, "eps.json.gz", N_BOOT)
    return rep


def test_rule_comparison_is_summed_over_merged_shards(tmp_path):
    """Episodes that record the path-branch max against the candidate-only rule: the merged
    row sums them over its shards and the markdown says so; rows without them say nothing."""
    shards = []
    for k in range(2):
        row = _row("gt s0", 10)
        row["episodes"] = row["episodes"][6 * k : 6 * (k + 1)]
        for e in row["episodes"]:
            e.update(
                lookahead_decisions=4, rules_differ=1, lookahead_branches=10, lookahead_leads=2
            )
            e.update(margin_branches=5, margin_sum=-5.0 * (k + 1), margin_max=-0.5 * (k + 1))
        folder = _run_folder(tmp_path, f"shard{k}", [row])
        rep = json.loads((folder / "results.json").read_text())
        (folder / "results.json").write_text(json.dumps({**rep, "shard": [k, 2]}))
        shards.append(folder)
    shards.append(_run_folder(tmp_path, "sv", [_row("sv s0", 0)]))
    out = tmp_path / "out"
    out.mkdir()
    evaluation.write_report(out, evaluation.merge_reports(shards, N_BOOT), "eps.json.gz", N_BOOT)
    rows = _by_name(json.loads((out / "results.json").read_text()))
    assert rows["gt s0"]["lookahead_rules"] == {
        "lookahead_decisions": 48,
        "rules_differ": 12,
        "lookahead_branches": 120,
        "lookahead_leads": 24,
        "margin_branches": 60,
        "margin_mean": -1.5,
        "margin_max": -0.5,
    }
    assert "lookahead_rules" not in rows["sv s0"]
    md = (out / "results.md").read_text()
    assert "chose differently at 12 of 48 decisions with lookahead nodes (25.0 %)" in md
    assert "in 24 of 120 branches (20.0 %)" in md
    assert "mean -1.50, largest -0.50 over the 60 branches with lookahead nodes" in md


def test_merging_a_pooled_report_again_is_an_error_naming_its_rows(tmp_path, capsys):
    pooled_dir = tmp_path / "pooled"
    pooled_dir.mkdir()
    rep = evaluation.merge_reports(_seed_runs(tmp_path), N_BOOT, pool_seeds=True)
    evaluation.write_report(pooled_dir, rep, "eps.json.gz", N_BOOT)
    with pytest.raises(ValueError, match=r"--merge: .*pooled over seeds \(.*sv \(seeds") as info:
        evaluation.merge_reports([pooled_dir], N_BOOT)
    assert "per-seed reports" in str(info.value) and "\n" not in str(info.value)
    argv = ["--merge", str(pooled_dir), "--out", str(tmp_path / "again")]
    assert evaluate.main(argv) != 0
    assert "pooled over seeds" in capsys.readouterr().err
