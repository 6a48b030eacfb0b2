"""``vln-eval``: the comparison of candidate representations on the shipped val_unseen set.

For each configuration (single-view, HNR lookahead, ground-truth lookahead; optionally the
candidate-only scoring of the lookahead variants and the hard-target checkpoints) it runs the
episodes with `LookaheadAgent` and reports TL, NE, OSR, SR, SPL, nDTW, SDTW with 95 %
percentile-bootstrap intervals and the seconds per navigation step, as ``results.json`` and a
markdown table ``results.md``. An episode that cannot be run (a missing id, a start that is not
navigable, an unreachable goal, an error inside the episode) is reported as failed and
excluded; the others go on.

Configurations can run in separate processes (one per core) and be merged afterwards:
``--merge DIR ...`` reads each ``DIR/results.json``, writes one table and adds paired
differences (the same episodes, resampled together) of every configuration against the
first one.

Examples::

    vln-eval --limit 20
    vln-eval --variants single_view gt_lookahead --lookahead-ablation --out outputs/eval
    vln-eval --variants single_view --out outputs/eval_sv &
    vln-eval --variants hnr_lookahead --out outputs/eval_hnr
    vln-eval --merge outputs/eval_sv outputs/eval_hnr --out outputs/eval
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vln_policy import metrics as vm
from vln_policy.agent import VARIANTS
from vln_policy.cli.common import (
    ASSETS,
    DEFAULT_EPISODES,
    DEFAULT_GROUND_TRUTH,
    DEFAULT_HOUSES,
    add_model_arguments,
    load_setup,
)

__all__ = ["main", "build_parser", "markdown_table"]

logger = logging.getLogger(__name__)

LABELS = {
    "single_view": "single-view candidates (no lookahead)",
    "hnr_lookahead": "HNR lookahead",
    "gt_lookahead": "ground-truth lookahead",
}


@dataclass(frozen=True)
class RunSpec:
    """One evaluated configuration."""

    name: str  # row label
    variant: str  # candidate representation
    policy: Path | None  # checkpoint (None: default for the variant)
    candidate_only: bool  # no path-branch max


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vln-eval", description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=Path, default=DEFAULT_EPISODES, help="R2R-CE episode file")
    p.add_argument("--ground-truth", type=Path, default=None, help="dense ground-truth file")
    p.add_argument("--houses-dir", type=Path, default=DEFAULT_HOUSES, help="house specs folder")
    p.add_argument(
        "--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS), help="variants to run"
    )
    p.add_argument("--episode-ids", nargs="+", default=None, help="only these episode ids")
    p.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    p.add_argument(
        "--shard",
        default=None,
        metavar="I/N",
        help="only episodes k with k %% N == I (after --limit): run N processes, then --merge",
    )
    p.add_argument("--batch-size", type=int, default=4, help="episodes run in lock-step")
    p.add_argument(
        "--lookahead-ablation",
        action="store_true",
        help="also run the lookahead variants with candidate scores only",
    )
    p.add_argument(
        "--target-ablation",
        action="store_true",
        help="also run the hard-target checkpoints assets/policy/policy_<variant>_hard.pt",
    )
    p.add_argument(
        "--label",
        default=None,
        help="row label of the (single) configuration, e.g. 'single-view, hard target'",
    )
    p.add_argument("--n-bootstrap", type=int, default=1000, help="bootstrap resamples")
    p.add_argument(
        "--merge",
        nargs="+",
        type=Path,
        default=None,
        metavar="DIR",
        help="merge the results.json of earlier runs (no episode is run); the first "
        "configuration is the baseline of the paired differences",
    )
    add_model_arguments(p)
    p.add_argument("--out", type=Path, default=Path("outputs/eval"), help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def _specs(args) -> tuple[list[RunSpec], list[str]]:
    specs, notes = [], []
    for v in args.variants:
        specs.append(RunSpec(LABELS[v], v, args.policy, args.candidate_only))
        if args.lookahead_ablation and v != "single_view":
            specs.append(RunSpec(f"{LABELS[v]}, candidate scores only", v, args.policy, True))
        if args.target_ablation:
            hard = ASSETS / "policy" / f"policy_{v}_hard.pt"
            if hard.is_file():
                specs.append(RunSpec(f"{LABELS[v]}, hard target", v, hard, args.candidate_only))
            else:
                notes.append(
                    f"hard-target row of {v} skipped: {hard} is missing (train it with "
                    f"vln-train policy --variant {v} --target hard)"
                )
    return specs, notes


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """A markdown table: mean and [95 % CI] per metric, valid / failed counts, s per step."""
    head = "| configuration | n | failed | TL | NE | OSR | SR | SPL | nDTW | SDTW | s/step |"
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        s = r["summary"]
        cells = [r["name"], str(s["n_valid"]), str(len(s["excluded"]))]
        for k in vm.METRIC_NAMES:
            if k not in s["mean"]:
                cells.append("-")
                continue
            scale = 1.0 if k in ("tl", "ne") else 100.0
            lo, hi = s["ci"][k]
            cells.append(f"{scale * s['mean'][k]:.2f} [{scale * lo:.2f}, {scale * hi:.2f}]")
        cells.append(f"{r['seconds_per_step']:.2f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


PAIRED_METRICS = ("sr", "spl", "osr", "ndtw", "ne")


def paired_differences(
    rows: list[dict[str, Any]], n_bootstrap: int = 1000, seed: int = 0
) -> list[dict[str, Any]]:
    """Mean difference of every row against ``rows[0]`` on the episodes both completed, with
    a 95 % paired bootstrap interval (episodes resampled together) per metric."""
    import numpy as np

    if len(rows) < 2:
        return []
    base = {e["episode_id"]: e for e in rows[0]["episodes"] if "sr" in e}
    out = []
    for r in rows[1:]:
        other = {e["episode_id"]: e for e in r["episodes"] if "sr" in e}
        common = [k for k in base if k in other]
        entry: dict[str, Any] = {"name": r["name"], "baseline": rows[0]["name"], "n": len(common)}
        if common:
            diff = np.array(
                [[other[k][m] - base[k][m] for m in PAIRED_METRICS] for k in common], np.float64
            )
            ci = vm.bootstrap_ci(diff, n_bootstrap, 0.95, np.random.default_rng(seed))
            entry["mean"] = {m: float(diff[:, i].mean()) for i, m in enumerate(PAIRED_METRICS)}
            entry["ci"] = {
                m: [float(ci[i, 0]), float(ci[i, 1])] for i, m in enumerate(PAIRED_METRICS)
            }
        out.append(entry)
    return out


def paired_table(diffs: list[dict[str, Any]]) -> str:
    """Markdown table of `paired_differences` (SR, SPL, OSR, nDTW in points; NE in m)."""
    if not diffs:
        return ""
    head = (
        "| configuration - "
        + diffs[0]["baseline"]
        + " | n | "
        + " | ".join("d" + m.upper() if m != "ndtw" else "dnDTW" for m in PAIRED_METRICS)
        + " |"
    )
    lines = [head, "|" + "---|" * (2 + len(PAIRED_METRICS))]
    for d in diffs:
        cells = [d["name"], str(d["n"])]
        for m in PAIRED_METRICS:
            if "mean" not in d:
                cells.append("-")
                continue
            scale = 1.0 if m == "ne" else 100.0
            lo, hi = d["ci"][m]
            cells.append(f"{scale * d['mean'][m]:+.2f} [{scale * lo:+.2f}, {scale * hi:+.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _run_spec(spec: RunSpec, args, episodes, gts, worlds, bar) -> dict[str, Any]:
    from vln_policy.agent import LookaheadAgent
    from vln_policy.env import EnvConfig, VLNEnv

    setup = load_setup(
        spec.variant,
        spec.policy,
        args.waypoints,
        args.hnr,
        args.clip,
        args.waypoint_source,
        args.max_decisions,
        spec.candidate_only,
        args.seed,
    )
    agent = LookaheadAgent(setup.models, setup.config)
    env_cfg = EnvConfig(resolution=112)
    results: list[vm.EpisodeMetrics | vm.EpisodeFailure] = []
    per_episode: list[dict[str, Any]] = []
    decisions, seconds = 0, 0.0
    ready = []
    for ep in episodes:
        if isinstance(ep, vm.EpisodeFailure):
            results.append(ep)
            continue
        try:
            if ep.scene_id not in worlds:
                from vln_policy.episodes.generator import world_for_scene

                worlds[ep.scene_id] = world_for_scene(ep.scene_id, args.houses_dir)
            gt = gts.get(ep.episode_id) if gts is not None and ep.episode_id in gts else None
            ready.append(VLNEnv(worlds[ep.scene_id], ep, env_cfg, ground_truth=gt))
        except (ValueError, FileNotFoundError) as exc:
            results.append(vm.EpisodeFailure(ep.episode_id, f"cannot start: {exc}"))
            if bar is not None:
                bar.update(1)

    def run_batch(envs):
        nonlocal decisions, seconds
        try:
            out = agent.run(envs)
        except Exception as exc:  # noqa: BLE001 - one bad episode must not stop the others
            if len(envs) > 1:
                for e in envs:
                    run_batch([e])
                return
            logger.warning("episode %s failed: %s", envs[0].episode.episode_id, exc)
            results.append(
                vm.EpisodeFailure(envs[0].episode.episode_id, f"{type(exc).__name__}: {exc}")
            )
            if bar is not None:
                bar.update(1)
            return
        for r in out:
            results.append(r.metrics)
            decisions += len(r.steps)
            seconds += sum(s.seconds for s in r.steps)
            per_episode.append(
                {
                    "episode_id": r.episode_id,
                    "n_decisions": len(r.steps),
                    "n_actions": r.n_actions,
                    **(r.metrics.as_dict() if hasattr(r.metrics, "as_dict") else {}),
                }
            )
            if bar is not None:
                bar.update(1)

    for s in range(0, len(ready), max(1, args.batch_size)):
        run_batch(ready[s : s + args.batch_size])
    summary = vm.aggregate(results, n_bootstrap=args.n_bootstrap)
    return {
        "name": spec.name,
        "variant": spec.variant,
        "candidate_only": spec.candidate_only,
        "policy": str(setup.policy_path) if setup.policy_path else None,
        "notes": setup.notes,
        "summary": summary.as_dict(),
        "seconds_per_step": seconds / max(1, decisions),
        "n_decisions": decisions,
        "episodes": per_episode,
    }


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if args.merge is not None:
        try:
            return _merge(args)
        except (ValueError, FileNotFoundError, KeyError) as exc:
            print(f"vln-eval: error: {exc}", file=sys.stderr)
            return 2
    if args.limit is not None and args.limit < 1:
        print(f"vln-eval: error: --limit: expected an int >= 1, got {args.limit}", file=sys.stderr)
        return 2
    try:
        return _main(args)
    except (ValueError, FileNotFoundError, TypeError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"vln-eval: error: {msg}", file=sys.stderr)
        return 2


def _main(args) -> int:
    import hnr_taichi
    from vln_policy.episodes import read_episodes, read_ground_truth

    hnr_taichi.init()
    t0 = time.perf_counter()
    # lenient: a bad episode (empty or too long instruction, bad pose, ...) is reported as
    # failed in place and the others go on
    eps = read_episodes(args.episodes, strict=False)
    rejected = dict(eps.rejected)
    if args.episode_ids is not None:
        episodes: list[Any] = []
        for eid in args.episode_ids:
            if eid in eps:
                episodes.append(eps.get(eid))
            elif str(eid) in rejected:
                episodes.append(vm.EpisodeFailure(str(eid), f"bad episode: {rejected[str(eid)]}"))
            else:
                episodes.append(vm.EpisodeFailure(str(eid), f"episode id {eid!r} not in file"))
    else:
        episodes = list(eps) + [
            vm.EpisodeFailure(str(eid), f"bad episode: {why}") for eid, why in eps.rejected
        ]
    if args.limit is not None:
        episodes = episodes[: args.limit]
    n_selected = len(episodes)
    if args.shard is not None:
        i, n = _parse_shard(args.shard)
        episodes = episodes[i::n]
    gt_path = args.ground_truth
    if gt_path is None and args.episodes == DEFAULT_EPISODES:
        gt_path = DEFAULT_GROUND_TRUTH
    gts = read_ground_truth(gt_path) if gt_path is not None and gt_path.is_file() else None
    specs, notes = _specs(args)
    if args.label is not None:
        if len(specs) != 1:
            raise ValueError(f"--label: expected one configuration to label, got {len(specs)}")
        specs = [RunSpec(args.label, specs[0].variant, specs[0].policy, specs[0].candidate_only)]
    for n in notes:
        print(n)
    worlds: dict[str, Any] = {}
    rows = []
    for spec in specs:
        bar = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=len(episodes), desc=spec.name[:40], unit="ep")
        row = _run_spec(spec, args, episodes, gts, worlds, bar)
        if bar is not None:
            bar.close()
        rows.append(row)
        for f in row["summary"]["excluded"]:
            print(f"[{spec.name}] episode {f['episode_id']} failed: {f['reason']}")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {
        "episodes_file": str(args.episodes),
        "n_episodes": len(episodes),
        "n_selected": n_selected,
        "shard": args.shard,
        "limit": args.limit,
        "max_decisions": args.max_decisions,
        "notes": notes,
        "configurations": rows,
        "seconds": time.perf_counter() - t0,
    }
    _write_report(args.out, report, args.episodes.name, args.n_bootstrap)
    return 0


def _write_report(out: Path, report: dict[str, Any], source: str, n_bootstrap: int) -> None:
    """``out/results.json`` and ``out/results.md`` (atomic), and the table on stdout."""
    from hnr_taichi.files import atomic_write_bytes, atomic_write_json

    rows = report["configurations"]
    report["paired_differences"] = paired_differences(rows, n_bootstrap)
    atomic_write_json(out / "results.json", report, indent=2)
    table = markdown_table(rows)
    paired = paired_table(report["paired_differences"])
    md = (
        f"# vln-eval on {source} ({report['n_episodes']} episodes)\n\n"
        "Means with 95 % bootstrap intervals; OSR, SR, SPL, nDTW, SDTW in %; TL, NE in m; "
        "failed episodes are excluded from the means.\n\n" + table
    )
    if paired:
        md += (
            "\nPaired differences on the episodes both configurations completed (95 % paired "
            "bootstrap intervals; points, NE in m):\n\n" + paired
        )
    for r in rows:
        md += f"\n- {r['name']}: " + "; ".join(r["notes"])
    atomic_write_bytes(out / "results.md", (md + "\n").encode())
    print(table)
    if paired:
        print(paired)
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard: expected I/N with integers, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def _combine_shards(rows: list[dict[str, Any]], n_bootstrap: int) -> dict[str, Any]:
    """One configuration's row from the rows of its shards (disjoint episodes)."""
    results: list[vm.EpisodeMetrics | vm.EpisodeFailure] = []
    episodes: list[dict[str, Any]] = []
    decisions, seconds = 0, 0.0
    for r in rows:
        for e in r["episodes"]:
            if "sr" in e:
                results.append(
                    vm.EpisodeMetrics(str(e["episode_id"]), *(e[k] for k in vm.METRIC_NAMES))
                )
        results.extend(
            vm.EpisodeFailure(str(f["episode_id"]), f["reason"]) for f in r["summary"]["excluded"]
        )
        episodes.extend(r["episodes"])
        decisions += int(r["n_decisions"])
        seconds += float(r["seconds_per_step"]) * int(r["n_decisions"])
    row = dict(rows[0])
    row.update(
        summary=vm.aggregate(results, n_bootstrap=n_bootstrap).as_dict(),
        seconds_per_step=seconds / max(1, decisions),
        n_decisions=decisions,
        episodes=episodes,
        n_shards=len(rows),
    )
    return row


def _merge(args) -> int:
    """``--merge``: one report from several runs' results.json (same episode file); rows of
    the same configuration from ``--shard`` runs are combined into one."""
    rows: list[dict[str, Any]] = []
    sources, n_eps, notes, seconds = set(), set(), [], 0.0
    for d in args.merge:
        path = Path(d) / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"--merge: expected {path} (a vln-eval output), not found")
        try:
            rep = json.loads(path.read_text())
            shard = rep.get("shard")
            rows.extend(dict(r, _shard=shard) for r in rep["configurations"])
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"--merge: {path} is not a vln-eval results.json ({exc})") from exc
        sources.add(rep.get("episodes_file"))
        n_eps.add(rep.get("n_selected", rep.get("n_episodes")))
        notes.extend(rep.get("notes", []))
        seconds += float(rep.get("seconds", 0.0))
    if len(sources) > 1:
        raise ValueError(
            f"--merge: the runs used different episode files {sorted(map(str, sources))}"
        )
    if len(n_eps) > 1:  # e.g. an ablation on the first N episodes: paired on the common ones
        notes.append(
            f"the runs selected different numbers of episodes ({sorted(n_eps)}): each row's n "
            "says how many it ran; paired differences use the episodes both rows ran"
        )
    groups: dict[Any, list[dict[str, Any]]] = {}  # shards of one configuration go together
    for k, r in enumerate(rows):
        key = ("shard", r["name"]) if r.pop("_shard") is not None else ("run", k)
        groups.setdefault(key, []).append(r)
    rows = [g[0] if len(g) == 1 else _combine_shards(g, args.n_bootstrap) for g in groups.values()]
    notes = list(dict.fromkeys(notes))
    report = {
        "episodes_file": next(iter(sources)),
        "n_episodes": max(n_eps),
        "merged_from": [str(d) for d in args.merge],
        "notes": notes,
        "configurations": rows,
        "seconds": seconds,
    }
    _write_report(args.out, report, Path(str(report["episodes_file"])).name, args.n_bootstrap)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
