"""vln-navigate and vln-eval on tiny settings: outputs, failed episodes, wrong checkpoints."""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
from pathlib import Path

import numpy as np
import pytest
from helpers import tiny_clip_config, tiny_policy, vln_cli_argv
from PIL import Image

from hnr_taichi.clip import ClipEncoder, random_clip
from vln_policy.agent import AgentConfig
from vln_policy.cli import evaluate, navigate
from vln_policy.episodes.r2r import Episode, Goal
from vln_policy.model import save_policy


def _not_blank(path: Path) -> bool:
    a = np.asarray(Image.open(path).convert("RGB")).astype(float)
    return a.std() > 5.0


def test_navigate_writes_map_and_cloud(vln_cli_files, tmp_path, capsys):
    out = tmp_path / "nav"
    eid = vln_cli_files["ids"][0]
    argv = [*vln_cli_argv(vln_cli_files), "--episode-id", eid, "--out", str(out), "--quiet"]
    argv += ["--panels", str(tmp_path / "panels")]
    assert navigate.main(argv) == 0
    text = capsys.readouterr().out
    assert "MISSING" in text and "vln-train waypoints" in text  # the fallback is named
    assert "SPL" in text and "NDTW" in text
    assert _not_blank(out / f"map_{eid}.png")
    assert _not_blank(out / f"cloud_{eid}.png")
    summary = json.loads((out / f"navigate_{eid}.json").read_text())
    assert set(summary["metrics"]) == {"tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw"}
    panels = sorted((tmp_path / "panels" / f"episode_{eid}").glob("decision_*.png"))
    assert len(panels) == summary["n_decisions"] > 0
    assert summary["panels"] == [str(p) for p in panels]
    assert _not_blank(panels[0])


def test_navigate_missing_episode_id(vln_cli_files, tmp_path, capsys):
    argv = [*vln_cli_argv(vln_cli_files), "--episode-id", "nope", "--out", str(tmp_path), "--quiet"]
    assert navigate.main(argv) == 1  # an input the job cannot use
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("vln-navigate: error: ") and "nope" in line


def test_checkpoint_of_another_model_is_a_clear_error(vln_cli_files, tmp_path, capsys):
    argv = [*vln_cli_argv(vln_cli_files), "--policy", str(vln_cli_files["root"] / "waypoints.pt")]
    argv += ["--out", str(tmp_path), "--quiet", "--no-cloud"]
    assert navigate.main(argv) == 1
    err = capsys.readouterr().err
    assert "waypoint_predictor" in err and "vln_policy" in err


def test_evaluate_reports_broken_episode_and_finishes_the_rest(vln_cli_files, tmp_path, capsys):
    out = tmp_path / "eval"
    argv = [*vln_cli_argv(vln_cli_files), "--variants", "single_view", "--out", str(out), "--quiet"]
    argv += ["--n-bootstrap", "50", "--episode-ids", *vln_cli_files["ids"], "broken", "missing-id"]
    assert evaluate.main(argv) == 0
    text = capsys.readouterr().out
    assert "broken" in text and "missing-id" in text
    report = json.loads((out / "results.json").read_text())
    row = report["configurations"][0]
    summary = row["summary"]
    assert summary["n_valid"] == 2
    assert {f["episode_id"] for f in summary["excluded"]} == {"broken", "missing-id"}
    assert set(summary["mean"]) == {"tl", "ne", "osr", "sr", "spl", "ndtw", "sdtw"}
    for lo, hi in summary["ci"].values():
        assert lo <= hi and math.isfinite(lo)
    assert row["seconds_per_step"] > 0
    md = (out / "results.md").read_text()
    for col in ("TL", "NE", "OSR", "SR", "SPL", "nDTW", "SDTW", "s/step"):
        assert col in md
    assert _not_blank(out / "results.png")  # SR / SPL / nDTW with their intervals


def test_evaluate_rejects_bad_limit(vln_cli_files, capsys):
    assert evaluate.main([*vln_cli_argv(vln_cli_files), "--limit", "0"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == "vln-eval: error: --limit: expected an int >= 1, got 0"


@pytest.mark.parametrize(
    ("module", "flags"),
    [
        ("navigate", ["--episode-id", "--variant", "--panels DIR", "--no-cloud", "--up", "-v"]),
        ("evaluate", ["--variants", "--shard I/N", "--merge DIR", "--instructions", "--label"]),
        ("lookahead_depth", ["--observed", "--resolutions", "--upsample", "--threads"]),
    ],
)
def test_command_help_lists_the_options(module, flags, capsys):
    import importlib

    main = importlib.import_module(f"vln_policy.cli.{module}").main
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    for flag in [*flags, "--episodes", "--hnr", "--waypoints", "--clip", "--out"]:
        assert flag in text, flag


def test_documented_command_lines_parse(tmp_path):
    """The flags the README's vln-eval / vln-navigate commands use keep their meaning."""
    from hnr_taichi.cli import parse

    line = "--max-decisions 10 --waypoint-source occupancy --variants hnr_lookahead "
    line += "--candidate-only --label 'HNR, candidate scores only' --limit 120 --shard 1/2 -v "
    line += "--episode-ids 3 4 --up 1,0,0,0,0,-1,0,1,0 --scenes-dir meshes/ --quiet"
    cfg = parse(evaluate.EvalConfig, shlex.split(line), prog="vln-eval")
    assert (cfg.max_decisions, cfg.waypoint_source, cfg.variants) == (
        10,
        "occupancy",
        ("hnr_lookahead",),
    )
    assert (
        cfg.candidate_only
        and cfg.verbose
        and cfg.quiet
        and cfg.label == "HNR, candidate scores only"
    )
    assert (cfg.limit, cfg.shard_index, cfg.episode_ids) == (120, (1, 2), ("3", "4"))
    assert cfg.scenes_dir == Path("meshes") and cfg.up_axis.tolist()[1] == [0, 0, -1]
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "results.json").write_text("{}")
    cfg = parse(
        evaluate.EvalConfig, ["--merge", str(tmp_path / "a"), "--out", "o"], prog="vln-eval"
    )
    assert cfg.merge == (tmp_path / "a",) and cfg.out == Path("o")
    nav = "--variant hnr_lookahead --panels p --episode-id 17 --house h.glb --no-cloud --up y"
    cfg = parse(navigate.NavigateConfig, shlex.split(nav), prog="vln-navigate")
    assert (cfg.variant, cfg.panels, cfg.episode_id, cfg.house) == (
        "hnr_lookahead",
        Path("p"),
        "17",
        Path("h.glb"),
    )
    assert cfg.no_cloud and cfg.up_axis == "+y" and not cfg.quiet


def test_train_cli_help_lists_config_fields(capsys):
    from vln_policy.cli import train

    assert train.main(["policy", "--help"]) == 0
    text = capsys.readouterr().out
    assert "--teacher-start" in text and "--variant" in text


def test_episode_with_empty_instruction_is_rejected():
    with pytest.raises(ValueError, match="instruction"):
        Episode("x", 0, "h", (0.0, 0.0, 0.0), 0.0, (Goal((1.0, 0.0, 0.0)),), "")


def _with_empty_instruction(src: Path, dst: Path) -> None:
    """A copy of ``src`` with one more episode whose instruction is empty (written raw: the
    `Episode` record refuses it)."""
    import gzip

    data = json.loads(gzip.decompress(src.read_bytes()))
    bad = json.loads(json.dumps(data["episodes"][0]))
    bad["episode_id"] = "empty-instruction"
    bad["instruction"]["instruction_text"] = "   "
    data["episodes"].append(bad)
    dst.write_bytes(gzip.compress(json.dumps(data).encode()))


def test_evaluate_reports_empty_instruction_and_merges_runs(vln_cli_files, tmp_path, capsys):
    eps = tmp_path / "eps_empty.json.gz"
    _with_empty_instruction(vln_cli_files["root"] / "eps.json.gz", eps)
    common = vln_cli_argv(vln_cli_files)
    common[common.index("--episodes") + 1] = str(eps)
    outs = []
    for name in ("a", "b"):
        out = tmp_path / name
        argv = [*common, "--variants", "single_view", "--out", str(out), "--quiet"]
        assert evaluate.main([*argv, "--n-bootstrap", "50", "--limit", "10"]) == 0
        outs.append(out)
    text = capsys.readouterr().out
    assert "empty-instruction" in text and "instruction_text" in text
    row = json.loads((outs[0] / "results.json").read_text())["configurations"][0]
    assert "empty-instruction" in {f["episode_id"] for f in row["summary"]["excluded"]}
    assert row["summary"]["n_valid"] == 2  # the broken start fails too, the rest ran

    merged = tmp_path / "merged"
    argv = ["--merge", *map(str, outs), "--out", str(merged), "--n-bootstrap", "50"]
    assert evaluate.main(argv) == 0
    report = json.loads((merged / "results.json").read_text())
    assert len(report["configurations"]) == 2
    (diff,) = report["paired_differences"]
    assert diff["n"] == 2
    for m in ("sr", "spl", "ne"):  # the same deterministic run twice: no difference
        assert diff["mean"][m] == pytest.approx(0.0, abs=1e-12)
    assert "Paired differences" in (merged / "results.md").read_text()
    assert evaluate.main(["--merge", str(tmp_path / "nothing"), "--out", str(merged)]) == 2
    assert "results.json" in capsys.readouterr().err


def test_evaluate_shards_merge_into_the_whole_run(vln_cli_files, tmp_path):
    common = [*vln_cli_argv(vln_cli_files), "--variants", "single_view", "--quiet"]
    common += ["--n-bootstrap", "50"]
    ids = ["--episode-ids", *vln_cli_files["ids"], "broken"]
    whole_argv = [*common, *ids, "--label", "whole run", "--out", str(tmp_path / "whole")]
    assert evaluate.main(whole_argv) == 0
    for i in range(2):
        argv = [*common, *ids, "--shard", f"{i}/2", "--out", str(tmp_path / f"s{i}")]
        assert evaluate.main(argv) == 0
    argv = ["--merge", str(tmp_path / "s0"), str(tmp_path / "s1"), "--out", str(tmp_path / "m")]
    assert evaluate.main([*argv, "--n-bootstrap", "50"]) == 0
    whole = json.loads((tmp_path / "whole" / "results.json").read_text())["configurations"][0]
    (merged,) = json.loads((tmp_path / "m" / "results.json").read_text())["configurations"]
    assert merged["n_shards"] == 2 and whole["name"] == "whole run"
    a, b = whole["summary"], merged["summary"]
    assert (a["n_valid"], len(a["excluded"])) == (b["n_valid"], len(b["excluded"])) == (2, 1)
    for k, v in a["mean"].items():
        assert b["mean"][k] == pytest.approx(v, abs=1e-12)
    assert evaluate.main([*common, "--shard", "2/2", "--out", str(tmp_path / "bad")]) == 2


def test_policy_with_retired_or_unknown_agent_setting(vln_cli_files, tmp_path):
    """A retired setting in an older checkpoint is dropped with a note; an unknown one is an
    error naming the file and the setting."""
    from vln_policy.checkpoints import load_setup

    r = vln_cli_files["root"]
    clip = ClipEncoder(random_clip(tiny_clip_config(), seed=0))
    agent = dataclasses.asdict(AgentConfig(variant="single_view", waypoint_source="occupancy"))
    old = tmp_path / "old.pt"
    meta = {"agent": {**agent, "lookahead_depth_size": 16}, "clip": str(r / "clip.pt")}
    save_policy(old, tiny_policy(clip), meta)
    loaded = load_setup("single_view", old, None, None, None, waypoint_source="occupancy")
    assert any("ignoring lookahead_depth_size=16" in n for n in loaded.notes)
    assert loaded.config.waypoint_depth_size == AgentConfig().waypoint_depth_size
    bad = tmp_path / "bad.pt"
    save_policy(bad, tiny_policy(clip), {**meta, "agent": {**agent, "warp_drive": 1}})
    with pytest.raises(ValueError, match=r"bad\.pt.*warp_drive"):
        load_setup("single_view", bad, None, None, None, waypoint_source="occupancy")


def test_recorded_clip_path_resolves_inside_the_assets_folder(vln_cli_files, tmp_path, monkeypatch):
    """A policy that recorded its CLIP as ``assets/clip/<file>`` (relative to the checkout it
    was trained in) loads that CLIP from another working folder, from the assets folder; other
    specs are kept as they are."""
    from vln_policy import checkpoints

    r = vln_cli_files["root"]
    assets = tmp_path / "assets_copy"
    (assets / "clip").mkdir(parents=True)
    (assets / "clip" / "mine.pt").write_bytes((r / "clip.pt").read_bytes())
    monkeypatch.setenv("HNR_TAICHI_ASSETS", str(assets))
    monkeypatch.chdir(tmp_path)
    assert checkpoints.recorded_asset("assets/clip/mine.pt") == str(assets / "clip" / "mine.pt")
    assert checkpoints.recorded_asset("assets/clip/absent.pt") == "assets/clip/absent.pt"
    assert checkpoints.recorded_asset("synthetic") == "synthetic"
    assert checkpoints.recorded_asset(None) is None
    clip = ClipEncoder(random_clip(tiny_clip_config(), seed=0))
    agent = dataclasses.asdict(AgentConfig(variant="single_view", waypoint_source="occupancy"))
    policy = tmp_path / "p.pt"
    save_policy(policy, tiny_policy(clip), {"agent": agent, "clip": "assets/clip/mine.pt"})
    loaded = checkpoints.load_setup(
        "single_view", policy, None, None, None, waypoint_source="occupancy"
    )
    assert loaded.clip_spec == str(assets / "clip" / "mine.pt")


def test_decision_budget_is_the_policy_s_own_unless_given(vln_cli_files, tmp_path):
    """Without --max-decisions a policy runs with the budget it was trained with (its recorded
    AgentConfig.max_decisions); a given budget wins; a policy recording none gets 15."""
    from vln_policy.checkpoints import FALLBACK_MAX_DECISIONS, load_setup

    r = vln_cli_files["root"]
    clip = ClipEncoder(random_clip(tiny_clip_config(), seed=0))
    agent = dataclasses.asdict(
        AgentConfig(variant="single_view", waypoint_source="occupancy", max_decisions=7)
    )
    policy = tmp_path / "p.pt"
    save_policy(policy, tiny_policy(clip), {"agent": agent, "clip": str(r / "clip.pt")})
    kw = {"waypoint_source": "occupancy"}
    assert load_setup("single_view", policy, None, None, None, **kw).config.max_decisions == 7
    given = load_setup("single_view", policy, None, None, None, max_decisions=3, **kw)
    assert given.config.max_decisions == 3
    bare = tmp_path / "bare.pt"
    save_policy(bare, tiny_policy(clip), {"clip": str(r / "clip.pt")})
    loaded = load_setup("single_view", bare, None, None, None, **kw)
    assert loaded.config.max_decisions == FALLBACK_MAX_DECISIONS == 15


def test_hnr_of_another_clip_is_refused_and_the_policy_s_own_hnr_is_the_default(
    vln_cli_files, tmp_path
):
    """HNR predicts one CLIP's features: an HNR checkpoint recording another CLIP file than the
    policy's is an error naming both; without --hnr the policy's recorded HNR is used."""
    from hnr_taichi.clip import save_clip
    from hnr_taichi.model import HNR, HNRConfig
    from hnr_taichi.pretrain import clip_file_sha256
    from vln_policy.checkpoints import check_hnr_clip, load_setup

    r = vln_cli_files["root"]
    mine, other = r / "clip.pt", tmp_path / "other_clip.pt"
    clip_b = random_clip(tiny_clip_config(), seed=1)
    save_clip(other, clip_b.model, clip_b.config)
    cfg = HNRConfig.small()
    hnr = tmp_path / "hnr.pt"
    HNR(cfg).save(hnr, extra={"clip": str(other), "clip_sha256": clip_file_sha256(str(other))})
    check_hnr_clip(hnr, str(other))
    check_hnr_clip(hnr, "random")  # random weights: no file to compare
    with pytest.raises(ValueError, match=r"--hnr: .*hnr\.pt.*other_clip\.pt.*clip\.pt"):
        check_hnr_clip(hnr, str(mine))
    clip = ClipEncoder(random_clip(tiny_clip_config(), seed=0))
    agent = dataclasses.asdict(AgentConfig(variant="hnr_lookahead", waypoint_source="occupancy"))
    policy = tmp_path / "p.pt"
    save_policy(policy, tiny_policy(clip), {"agent": agent, "clip": str(mine), "hnr": str(hnr)})
    with pytest.raises(ValueError, match="predicts the features of the CLIP"):
        load_setup("hnr_lookahead", policy, None, None, None, waypoint_source="occupancy")
    loaded = load_setup(
        "hnr_lookahead", policy, None, None, str(other), waypoint_source="occupancy"
    )
    assert any(n.startswith(f"hnr: {hnr}") for n in loaded.notes)


def test_command_modules_re_export_what_moved_to_the_library():
    """The evaluation, loading and drawing that moved out of the command-line modules stay
    importable under their old names there (the same objects as the library's)."""
    from vln_policy import checkpoints, evaluation, lookahead_depth, plots
    from vln_policy.cli import common
    from vln_policy.cli import lookahead_depth as lookahead_depth_cli

    for name in (
        "PAIRED_METRICS",
        "SWAP_SUFFIX",
        "RunSpec",
        "display_order",
        "instruction_differences",
        "instruction_table",
        "markdown_table",
        "paired_differences",
        "paired_table",
    ):
        assert getattr(evaluate, name) is getattr(evaluation, name), name
    assert evaluate._combine_rows is evaluation.combine_rows
    assert evaluate._write_report is evaluation.write_report
    assert evaluate._is_skipped is evaluation.is_skipped
    for name in (
        "ASSETS",
        "DEFAULT_CLIP",
        "LEGACY_AGENT_SETTINGS",
        "RETIRED_AGENT_SETTINGS",
        "LoadedSetup",
        "default_policy_path",
        "load_setup",
    ):
        assert getattr(common, name) is getattr(checkpoints, name), name
    assert lookahead_depth_cli.evaluate_lookahead_depth is lookahead_depth.evaluate_lookahead_depth
    assert navigate.draw_map is plots.draw_map and navigate.draw_cloud is plots.draw_cloud
    assert navigate._auto_variant is checkpoints.auto_variant
