"""Evaluation of navigation configurations on an episode set: the library behind ``vln-eval``.

- `RunSpec` names one configuration (a candidate representation, a policy checkpoint,
  candidate-only scoring, true or swapped instructions); `select_episodes` picks the episodes
  of a run (ids, a limit, a shard), `run_configuration` runs them with `LookaheadAgent` and
  returns the configuration's row: per-episode records and TL, NE, OSR, SR, SPL, nDTW, SDTW
  with 95 % bootstrap intervals (`vln_policy.metrics.aggregate`), the seconds per step.
  Episodes that cannot run are failures (`is_skipped` tells the skipped ones, without a donor
  instruction), excluded from the means.
- Paired statistics: `paired_differences` (every row against the first row with the same
  instructions) and `instruction_differences` (swapped minus true instructions of one
  configuration), on the episodes both rows completed with a 95 % paired bootstrap.
- Tables: `markdown_table`, `paired_table`, `instruction_table` (rows in `display_order`);
  `write_report` writes ``results.json``, ``results.md`` and ``results.png``.
- Merging: `combine_rows` (the shards of one configuration), `merge_reports` (one report from
  several runs' ``results.json``, every summary recomputed), `pool_seed_rows` (one row per
  configuration from the rows of its training seeds, "X s0", "X s1", ...: the seeds' mean
  per episode; ``--pool-seeds``, whose differences use the pooled rows).

Every interval resamples *paths*, not episodes: the paraphrased instructions of one path
(episodes sharing ``(scene_id, trajectory_id)``) share their outcome, so the path is the unit
of independence (``"bootstrap_unit": "path"`` and ``"n_paths"`` in every summary and paired
difference); records without their path (reports written before the path bootstrap) fall back
to the episode bootstrap. Paired differences resample the same paths in both configurations.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hnr_taichi import checks
from vln_policy import metrics as vm
from vln_policy.episodes.r2r import Episode
from vln_policy.episodes.swap import InstructionSwap, path_key, swapped_episode

if TYPE_CHECKING:
    from vln_policy.checkpoints import LoadedSetup
    from vln_policy.episodes.r2r import EpisodeSet

__all__ = [
    "PAIRED_METRICS",
    "SWAP_SUFFIX",
    "RunSpec",
    "combine_rows",
    "display_order",
    "instruction_differences",
    "instruction_table",
    "is_skipped",
    "markdown_table",
    "merge_reports",
    "paired_differences",
    "paired_table",
    "pool_seed_rows",
    "run_configuration",
    "select_episodes",
    "write_report",
]

logger = logging.getLogger(__name__)

SWAP_SUFFIX = " (swapped instructions)"
"""Appended to the label of a configuration run with swapped instructions."""

SEED_LABEL = re.compile(r"^(?P<base>.+) s(?P<seed>\d+)$")
"""A row label of one training seed of a configuration, "<base> s<seed>" (``--pool-seeds``)."""


@dataclass(frozen=True)
class RunSpec:
    """One evaluated configuration."""

    name: str  # row label
    variant: str  # candidate representation
    policy: Path | None  # checkpoint (None: default for the variant)
    candidate_only: bool  # no path-branch max
    instructions: str = "true"  # "true": the episode's own instruction; "swapped": a donor's

    def __post_init__(self) -> None:
        checks.one_of("instructions", self.instructions, ("true", "swapped"))


def _instructions(row: dict[str, Any]) -> str:
    """A row's instruction mode (rows of reports written before swaps: "true")."""
    return str(row.get("instructions", "true"))


def _base_name(row: dict[str, Any]) -> str:
    """The configuration a row runs, without the swapped-instructions suffix."""
    name = str(row["name"])
    return name.removesuffix(SWAP_SUFFIX) if _instructions(row) == "swapped" else name


def display_order(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows in report order, except that every swapped-instruction row comes right after the
    true-instruction row of the same configuration."""
    out: list[dict[str, Any]] = []
    placed: set[int] = set()
    for k, r in enumerate(rows):
        if k in placed:
            continue
        out.append(r)
        placed.add(k)
        if _instructions(r) == "true":
            for j, other in enumerate(rows):
                if j not in placed and _instructions(other) == "swapped":
                    if _base_name(other) == r["name"]:
                        out.append(other)
                        placed.add(j)
    return out


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """A markdown table: mean and [95 % CI] per metric, valid / path / failed counts, s per
    step; swapped-instruction rows right below their true-instruction rows."""
    head = (
        "| configuration | n | paths | failed | TL | NE | OSR | SR | SPL | nDTW | SDTW | s/step |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in display_order(rows):
        s = r["summary"]
        n_paths = s.get("n_paths")
        cells = [
            r["name"],
            str(s["n_valid"]),
            "-" if n_paths is None else str(n_paths),
            str(len(s["excluded"])),
        ]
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


def _record_path(record: dict[str, Any]) -> tuple[str, int] | None:
    """The path ``(scene_id, trajectory_id)`` of a per-episode record, None if not recorded."""
    if "scene_id" in record and "trajectory_id" in record:
        return (str(record["scene_id"]), int(record["trajectory_id"]))
    return None


def _paths_of(records: list[dict[str, Any]]) -> dict[str, tuple[str, int]] | None:
    """episode_id -> path for these records; None when any of them lacks its path (reports
    written before the path bootstrap, whose episode file is gone): the episode bootstrap."""
    paths = {}
    for e in records:
        key = _record_path(e)
        if key is None:
            return None
        paths[str(e["episode_id"])] = key
    return paths


def _paired(
    base: dict[str, Any], other: dict[str, Any], n_bootstrap: int, seed: int
) -> dict[str, Any]:
    """``other - base`` on the episodes both completed, the same paths resampled in both."""
    import numpy as np

    base_eps = {e["episode_id"]: e for e in base["episodes"] if "sr" in e}
    other_eps = {e["episode_id"]: e for e in other["episodes"] if "sr" in e}
    common = [k for k in base_eps if k in other_eps]
    paths = _paths_of([base_eps[k] for k in common])
    entry: dict[str, Any] = {
        "name": other["name"],
        "baseline": base["name"],
        "n": len(common),
        "bootstrap_unit": "episode" if paths is None else "path",
        "n_paths": None if paths is None else len(set(paths.values())),
    }
    if common:
        diff = np.array(
            [[other_eps[k][m] - base_eps[k][m] for m in PAIRED_METRICS] for k in common],
            np.float64,
        )
        clusters = None if paths is None else [paths[k] for k in common]
        ci = vm.bootstrap_ci(diff, n_bootstrap, 0.95, np.random.default_rng(seed), clusters)
        entry["mean"] = {m: float(diff[:, i].mean()) for i, m in enumerate(PAIRED_METRICS)}
        entry["ci"] = {m: [float(ci[i, 0]), float(ci[i, 1])] for i, m in enumerate(PAIRED_METRICS)}
    return entry


def paired_differences(
    rows: list[dict[str, Any]], n_bootstrap: int = 1000, seed: int = 0
) -> list[dict[str, Any]]:
    """Mean difference of every row against the first row with the same instructions (true
    or swapped), on the episodes both completed, with a 95 % paired bootstrap interval per
    metric: the same paths are resampled in both configurations."""
    out = []
    for mode in ("true", "swapped"):
        group = [r for r in rows if _instructions(r) == mode]
        out.extend(_paired(group[0], r, n_bootstrap, seed) for r in group[1:])  # [] if < 2
    return out


def instruction_differences(
    rows: list[dict[str, Any]], n_bootstrap: int = 1000, seed: int = 0
) -> list[dict[str, Any]]:
    """Swapped minus true instructions for every configuration run both ways (rows paired by
    name: "X (swapped instructions)" with "X"; of several rows named "X", the one sharing the
    most completed episodes, the first on ties), on the episodes both completed, the same
    paths resampled in both."""

    def completed(row: dict[str, Any]) -> set[str]:
        return {str(e["episode_id"]) for e in row["episodes"] if "sr" in e}

    out = []
    for r in rows:
        if _instructions(r) != "swapped":
            continue
        partners = [t for t in rows if _instructions(t) == "true" and t["name"] == _base_name(r)]
        if partners:
            done = completed(r)
            best = max(partners, key=lambda t: len(completed(t) & done))  # first of the ties
            out.append(_paired(best, r, n_bootstrap, seed))
    return out


def _diff_lines(diffs: list[dict[str, Any]], first: str, names: list[str]) -> list[str]:
    head = (
        f"| {first} | n | paths | "
        + " | ".join("d" + m.upper() if m != "ndtw" else "dnDTW" for m in PAIRED_METRICS)
        + " |"
    )
    lines = [head, "|" + "---|" * (3 + len(PAIRED_METRICS))]
    for d, name in zip(diffs, names, strict=True):
        n_paths = d.get("n_paths")
        cells = [name, str(d["n"]), "-" if n_paths is None else str(n_paths)]
        for m in PAIRED_METRICS:
            if "mean" not in d:
                cells.append("-")
                continue
            scale = 1.0 if m == "ne" else 100.0
            lo, hi = d["ci"][m]
            cells.append(f"{scale * d['mean'][m]:+.2f} [{scale * lo:+.2f}, {scale * hi:+.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def paired_table(diffs: list[dict[str, Any]]) -> str:
    """Markdown table(s) of `paired_differences` (SR, SPL, OSR, nDTW in points; NE in m),
    one per baseline."""
    tables = []
    for baseline in dict.fromkeys(d["baseline"] for d in diffs):
        group = [d for d in diffs if d["baseline"] == baseline]
        lines = _diff_lines(group, f"configuration - {baseline}", [d["name"] for d in group])
        tables.append("\n".join(lines) + "\n")
    return "\n".join(tables)


def instruction_table(diffs: list[dict[str, Any]]) -> str:
    """Markdown table of `instruction_differences`: one row per configuration, swapped minus
    true instructions."""
    if not diffs:
        return ""
    names = [d["baseline"] for d in diffs]
    lines = _diff_lines(diffs, "configuration: swapped - true instructions", names)
    return "\n".join(lines) + "\n"


def select_episodes(
    eps: EpisodeSet,
    episode_ids: Sequence[str] | None = None,
    limit: int | None = None,
    shard: tuple[int, int] | None = None,
) -> tuple[list[Episode | vm.EpisodeFailure], int]:
    """The episodes of a run from an episode file read leniently (``read_episodes(...,
    strict=False)``): those of ``episode_ids`` in that order (None: all, then the rejected
    ones), the first ``limit`` of them, then every N-th from I of ``shard`` ``(I, N)``. A
    missing id or a rejected episode is an `EpisodeFailure` in its place. Returns the episodes
    and how many were selected before the shard."""
    rejected = dict(eps.rejected)
    if episode_ids is not None:
        episodes: list[Any] = []
        for eid in episode_ids:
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
    if limit is not None:
        episodes = episodes[:limit]
    n_selected = len(episodes)
    if shard is not None:
        i, n = shard
        episodes = episodes[i::n]
    return episodes, n_selected


def _swapped_episodes(
    episodes: list[Any], swap: InstructionSwap, lookup
) -> list[Episode | vm.EpisodeFailure]:
    """The run's episodes with their donors' instructions; those without a donor become
    failures whose reason says why (reported as skipped)."""
    out: list[Episode | vm.EpisodeFailure] = []
    for ep in episodes:
        if isinstance(ep, vm.EpisodeFailure):
            out.append(ep)
        elif ep.episode_id in swap.donors:
            out.append(swapped_episode(ep, lookup.get(swap.donors[ep.episode_id])))
        else:
            reason = swap.skipped.get(ep.episode_id, "no donor instruction")
            out.append(vm.EpisodeFailure(ep.episode_id, reason))
    return out


def run_configuration(
    spec: RunSpec,
    setup: LoadedSetup,
    episodes: Sequence[Episode | vm.EpisodeFailure],
    gts: Any,
    worlds: Any,
    *,
    episodes_file: object,
    batch_size: int = 4,
    n_bootstrap: int = 1000,
    bar: Any = None,
    swap: InstructionSwap | None = None,
    lookup: Any = None,
) -> dict[str, Any]:
    """Run ``episodes`` in the configuration ``spec`` with the models and agent settings of
    ``setup`` (`vln_policy.checkpoints.load_setup`), ``batch_size`` episodes in lock-step, and
    return the configuration's row of a ``results.json``: the per-episode records, the summary
    with ``n_bootstrap`` path-bootstrap resamples, the seconds per step.

    ``worlds.get(scene_id)`` gives an episode's world and ``gts.get(episode, world)`` its nDTW
    reference (`vln_policy.cli.scenes.SceneWorlds`, `References`); `EpisodeFailure` entries and
    episodes that cannot start or raise are failures (an error message that does not name
    ``episodes_file`` gets it in front), the others go on. ``bar`` (a tqdm bar, or None) is
    advanced by one per episode. A swapped-instruction ``spec`` needs ``swap`` (the donor
    mapping) and ``lookup`` (the episodes the donors are taken from, by id); episodes without
    a donor become skipped failures."""
    from vln_policy.agent import LookaheadAgent
    from vln_policy.env import EnvConfig, VLNEnv

    swapped = spec.instructions == "swapped"
    if swapped:
        if swap is None or lookup is None:
            raise ValueError(f"{spec.name}: swapped instructions need the donor mapping")
        episodes = _swapped_episodes(episodes, swap, lookup)
    agent = LookaheadAgent(setup.models, setup.config)
    env_cfg = EnvConfig(resolution=112)
    results: list[vm.EpisodeMetrics | vm.EpisodeFailure] = []
    per_episode: list[dict[str, Any]] = []
    paths = {ep.episode_id: path_key(ep) for ep in episodes if isinstance(ep, Episode)}
    decisions, seconds = 0, 0.0
    ready = []
    for ep in episodes:
        if isinstance(ep, vm.EpisodeFailure):
            results.append(ep)
            continue
        try:
            world = worlds.get(ep.scene_id)
            gt = gts.get(ep, world)
            ready.append(VLNEnv(world, ep, env_cfg, ground_truth=gt))
        except (ValueError, FileNotFoundError) as exc:
            msg = str(exc)
            if str(episodes_file) not in msg:
                msg = f"{episodes_file}: {msg}"
            results.append(vm.EpisodeFailure(ep.episode_id, f"cannot start: {msg}"))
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
            scene_id, trajectory_id = paths[r.episode_id]
            record = {
                "episode_id": r.episode_id,
                "scene_id": scene_id,
                "trajectory_id": trajectory_id,
                "n_decisions": len(r.steps),
                "n_actions": r.n_actions,
                **(r.metrics.as_dict() if hasattr(r.metrics, "as_dict") else {}),
            }
            looked = [st for st in r.steps if st.rules_differ is not None]
            if looked:  # lookahead nodes on the map: the two rules compared
                record.update(
                    lookahead_decisions=len(looked),
                    rules_differ=sum(bool(st.rules_differ) for st in looked),
                    lookahead_leads=sum(int(st.lookahead_leads or 0) for st in looked),
                    lookahead_branches=sum(int(st.branches or 0) for st in looked),
                )
                margins = [m for st in looked for m in st.lookahead_margins or []]
                if margins:
                    record.update(
                        margin_branches=len(margins),
                        margin_sum=float(sum(margins)),
                        margin_max=float(max(margins)),
                    )
            if swapped:
                record["instruction_from"] = swap.donors[r.episode_id]
            per_episode.append(record)
            if bar is not None:
                bar.update(1)

    for s in range(0, len(ready), max(1, batch_size)):
        run_batch(ready[s : s + batch_size])
    summary = vm.aggregate(results, n_bootstrap=n_bootstrap, paths=paths)
    row = {
        "name": spec.name,
        "variant": spec.variant,
        "candidate_only": spec.candidate_only,
        "instructions": spec.instructions,
        "policy": str(setup.policy_path) if setup.policy_path else None,
        "max_decisions": setup.config.max_decisions,
        "notes": setup.notes,
        "summary": summary.as_dict(),
        "seconds_per_step": seconds / max(1, decisions),
        "n_decisions": decisions,
        "episodes": per_episode,
    }
    if swapped:
        ids = [ep.episode_id for ep in episodes]
        row["instruction_swap"] = swap.restricted(ids).as_dict()
    return row


def lookahead_rule_stats(row: dict[str, Any]) -> dict[str, Any] | None:
    """The path-branch max against the candidate-only rule over a row's episodes: decisions
    with lookahead nodes on the map, those at which the two rules choose different actions,
    the candidates' branches there and those whose max is a lookahead node's score, and over
    the branches with lookahead nodes the mean and largest margin (best lookahead score minus
    the candidate's). None for a row without such decisions (single-view, pooled rows,
    reports from before the count)."""
    eps = [e for e in row.get("episodes", []) if "lookahead_decisions" in e]
    if not eps:
        return None
    keys = ("lookahead_decisions", "rules_differ", "lookahead_branches", "lookahead_leads")
    stats: dict[str, Any] = {k: sum(int(e[k]) for e in eps) for k in keys}
    with_margins = [e for e in eps if "margin_branches" in e]
    if with_margins:
        n = sum(int(e["margin_branches"]) for e in with_margins)
        stats.update(
            margin_branches=n,
            margin_mean=sum(float(e["margin_sum"]) for e in with_margins) / n,
            margin_max=max(float(e["margin_max"]) for e in with_margins),
        )
    return stats


def is_skipped(reason: str) -> bool:
    """Whether a failure's ``reason`` is a skip (an episode without a donor instruction)
    rather than an episode that failed."""
    return reason.startswith("no donor instruction")


def _difference_rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    """The rows of ``report`` its differences are computed on: those named in
    ``report["difference_rows"]``, in that order (every row of a name, in report order), or
    all its ``configurations`` when it has no such list."""
    rows = report["configurations"]
    names = report.get("difference_rows")
    if names is None:
        return rows
    by_name: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_name.setdefault(str(r["name"]), []).append(r)
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(
            f"difference_rows: expected names of configurations, got {missing!r} (not rows of "
            "the report)"
        )
    return [r for n in dict.fromkeys(names) for r in by_name[n]]


def write_report(out: Path, report: dict[str, Any], source: str, n_bootstrap: int) -> None:
    """``out/results.json``, ``out/results.md`` and the plot ``out/results.png`` (atomic), and
    the table on stdout: ``report`` gets the `paired_differences` and
    `instruction_differences` (``n_bootstrap`` resamples) of the rows named in its
    ``difference_rows`` (in that order, so the first true-instruction one is the baseline;
    `merge_reports` with ``pool_seeds``), or of all its ``configurations`` without that list;
    the main table shows all ``configurations``. ``source`` is the episode file's name in the
    markdown title."""
    from hnr_taichi.files import atomic_write_bytes, atomic_write_json

    rows = report["configurations"]
    for r in rows:
        stats = lookahead_rule_stats(r)
        if stats is not None:
            r["lookahead_rules"] = stats
    diff_rows = _difference_rows(report)
    report["paired_differences"] = paired_differences(diff_rows, n_bootstrap)
    report["instruction_differences"] = instruction_differences(diff_rows, n_bootstrap)
    atomic_write_json(out / "results.json", report, indent=2)
    table = markdown_table(rows)
    paired = paired_table(report["paired_differences"])
    instr = instruction_table(report["instruction_differences"])
    units = {r["summary"].get("bootstrap_unit", "episode") for r in rows}
    unit = (
        "paths resampled: the paraphrases of a path together"
        if units == {"path"}
        else "resampled by " + " / ".join(sorted(units))
    )
    md = (
        f"# vln-eval on {source} ({report['n_episodes']} episodes)\n\n"
        f"Means with 95 % bootstrap intervals ({unit}); OSR, SR, SPL, nDTW, SDTW in %; TL, NE "
        "in m; failed and skipped episodes are excluded from the means.\n\n" + table
    )
    if any("pooled_from" in r for r in rows):
        md += (
            '\nRows "X (seeds a, b, ...)" pool the training seeds "X sa", "X sb", ...: every '
            "metric is the seeds' mean per episode, on the episodes every seed completed, and "
            "the intervals resample paths. The differences below are those of the pooled rows "
            "(and of the rows without seeds).\n"
        )
    if paired:
        md += (
            "\nPaired differences on the episodes both configurations completed (95 % paired "
            "bootstrap intervals, the same paths resampled in both; points, NE in m):\n\n" + paired
        )
    if instr:
        md += (
            "\nInstruction use: swapped minus true instructions, the same configuration on the "
            "episodes both runs completed (95 % paired path bootstrap; points, NE in m):\n\n"
            + instr
        )
    for r in display_order(rows):
        notes = list(r["notes"])
        swap = r.get("instruction_swap")
        if swap is not None:
            notes.append(
                f"instructions of another path of the same house, goal more than "
                f"{swap['min_goal_distance_m']:g} m away (straight line), swap seed "
                f"{swap['seed']}; {len(swap['donors'])} episodes swapped, "
                f"{len(swap['skipped'])} skipped (no donor)"
            )
        rules = r.get("lookahead_rules")
        if rules is not None:
            d, b = rules["lookahead_decisions"], rules["lookahead_branches"]
            notes.append(
                f"path-branch max and candidate-only rule chose differently at "
                f"{rules['rules_differ']} of {d} decisions with lookahead nodes "
                f"({100 * rules['rules_differ'] / d:.1f} %); a lookahead node's score led its "
                f"branch in {rules['lookahead_leads']} of {b} branches "
                f"({100 * rules['lookahead_leads'] / max(1, b):.1f} %)"
            )
            if "margin_branches" in rules:
                notes.append(
                    f"best lookahead score minus its candidate's: mean {rules['margin_mean']:+.2f}"
                    f", largest {rules['margin_max']:+.2f} over the {rules['margin_branches']} "
                    "branches with lookahead nodes"
                )
        md += f"\n- {r['name']}: " + "; ".join(notes)
    atomic_write_bytes(out / "results.md", (md + "\n").encode())
    print(table)
    if paired:
        print(paired)
    if instr:
        print(instr)
    print(f"wrote {out / 'results.json'} and {out / 'results.md'}")
    try:
        from hnr_taichi.plots import save_figure
        from vln_policy.plots import navigation_results_figure

        fig = navigation_results_figure(display_order(rows), report["paired_differences"])
        print(f"wrote {save_figure(fig, out / 'results.png')}")
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:  # the numbers are written
        logger.warning("results.png not drawn: %s", exc)


def _episode_paths(source: object) -> dict[str, tuple[str, int]]:
    """episode_id -> path from an episode file, for reports whose records lack their path;
    empty when the file cannot be read."""
    from vln_policy.episodes import EpisodeFileError, read_episodes

    try:
        eps = read_episodes(str(source), strict=False)
    except (EpisodeFileError, OSError, TypeError):
        return {}
    return {ep.episode_id: path_key(ep) for ep in eps}


def combine_rows(
    rows: list[dict[str, Any]], n_bootstrap: int, file_paths: dict[str, tuple[str, int]]
) -> dict[str, Any]:
    """One configuration's row from the rows of its shards (disjoint episodes), or one row
    again, its summary recomputed with the path bootstrap. Records without their path take
    it from ``file_paths`` (the episode file); if some still lack it, the episode bootstrap."""
    results: list[vm.EpisodeMetrics | vm.EpisodeFailure] = []
    episodes: list[dict[str, Any]] = []
    decisions, seconds = 0, 0.0
    swaps = [r.get("instruction_swap") for r in rows]
    if any(sw is not None for sw in swaps):
        settings = {
            (sw["seed"], sw["min_goal_distance_m"]) if sw is not None else None for sw in swaps
        }
        if len(settings) > 1:
            raise ValueError(
                f"--merge: the shards of {rows[0]['name']!r} used different instruction swaps "
                f"(seed, min goal distance): {sorted(map(str, settings))}"
            )
    for r in rows:
        for e in r["episodes"]:
            if "sr" in e:
                results.append(
                    vm.EpisodeMetrics(str(e["episode_id"]), *(e[k] for k in vm.METRIC_NAMES))
                )
            if _record_path(e) is None and str(e["episode_id"]) in file_paths:
                scene_id, trajectory_id = file_paths[str(e["episode_id"])]
                e = {**e, "scene_id": scene_id, "trajectory_id": trajectory_id}
            episodes.append(e)
        results.extend(
            vm.EpisodeFailure(str(f["episode_id"]), f["reason"]) for f in r["summary"]["excluded"]
        )
        decisions += int(r["n_decisions"])
        seconds += float(r["seconds_per_step"]) * int(r["n_decisions"])
    paths = _paths_of([e for e in episodes if "sr" in e])
    row = dict(rows[0])
    row.update(
        summary=vm.aggregate(results, n_bootstrap=n_bootstrap, paths=paths).as_dict(),
        seconds_per_step=seconds / max(1, decisions),
        n_decisions=decisions,
        episodes=episodes,
    )
    if len(rows) > 1:
        row["n_shards"] = len(rows)
    if swaps[0] is not None:
        donors: dict[str, str] = {}
        skipped: dict[str, str] = {}
        for sw in swaps:
            donors.update(sw["donors"])
            skipped.update(sw["skipped"])
        row["instruction_swap"] = {**swaps[0], "donors": donors, "skipped": skipped}
    return row


def _summary_of_records(
    records: list[dict[str, Any]], excluded: list[vm.EpisodeFailure], n_bootstrap: int
) -> dict[str, Any]:
    """`vm.summarize_table` of per-episode records whose metrics may be fractions (the mean of
    several seeds), with the path bootstrap when every record has its path, as a dict."""
    import numpy as np

    paths = _paths_of(records)
    clusters = None if paths is None else [paths[str(e["episode_id"])] for e in records]
    table = np.array([[e[k] for k in vm.METRIC_NAMES] for e in records], dtype=np.float64)
    return vm.summarize_table(table, excluded, n_bootstrap, clusters=clusters).as_dict()


def _seed_groups(
    rows: list[dict[str, Any]],
) -> dict[tuple[str, str], list[tuple[int, dict[str, Any]]]]:
    """(base label, instruction mode) -> [(seed, row)] of the rows labelled "<base> s<seed>"
    (without the swapped-instructions suffix), in report order."""
    groups: dict[tuple[str, str], list[tuple[int, dict[str, Any]]]] = {}
    for r in rows:
        m = SEED_LABEL.match(_base_name(r))
        if m is not None:
            key = (m["base"], _instructions(r))
            groups.setdefault(key, []).append((int(m["seed"]), r))
    return groups


def _pool_group(
    base: str, mode: str, members: list[tuple[int, dict[str, Any]]], n_bootstrap: int
) -> dict[str, Any]:
    """The pooled row of one configuration's seed rows ``members`` (distinct seeds, sorted)."""
    seeds = [s for s, _ in members]
    rows = [r for _, r in members]
    seed_text = ", ".join(map(str, seeds))
    name = f"{base} (seeds {seed_text})" + (SWAP_SUFFIX if mode == "swapped" else "")
    swaps = [r.get("instruction_swap") for r in rows]
    settings = {(sw["seed"], sw["min_goal_distance_m"]) if sw is not None else None for sw in swaps}
    if len(settings) > 1:
        raise ValueError(
            f"--pool-seeds: the seeds of {name!r} used different instruction swaps (seed, min "
            f"goal distance): {sorted(map(str, settings))}"
        )
    done = [{str(e["episode_id"]): e for e in r["episodes"] if "sr" in e} for r in rows]
    failed = [
        {str(f["episode_id"]): str(f["reason"]) for f in r["summary"]["excluded"]} for r in rows
    ]
    all_ids = list(dict.fromkeys(k for d, f in zip(done, failed, strict=True) for k in (*d, *f)))
    records: list[dict[str, Any]] = []
    excluded: list[vm.EpisodeFailure] = []
    n_partial = 0
    for eid in all_ids:
        missing = [k for k, d in enumerate(done) if eid not in d]
        if not missing:
            first = done[0][eid]
            rec: dict[str, Any] = {"episode_id": first["episode_id"]}
            if _record_path(first) is not None:
                rec.update(scene_id=first["scene_id"], trajectory_id=first["trajectory_id"])
            for k in vm.METRIC_NAMES:
                rec[k] = sum(float(d[eid][k]) for d in done) / len(done)
            records.append(rec)
            continue
        reasons = [failed[k].get(eid, "not run") for k in missing]
        if len(missing) == len(rows) and len(set(reasons)) == 1:
            reason = reasons[0]  # excluded by every seed alike (e.g. skipped: no donor)
        else:
            n_partial += int(len(missing) < len(rows))
            which = ", ".join(str(seeds[k]) for k in missing)
            reason = f"not completed by seed {which}: {reasons[0]}"
        excluded.append(vm.EpisodeFailure(eid, reason))
    decisions = sum(int(r["n_decisions"]) for r in rows)
    seconds = sum(float(r["seconds_per_step"]) * int(r["n_decisions"]) for r in rows)
    notes = [
        f"the mean of seeds {seed_text} ({', '.join(repr(r['name']) for r in rows)}) per "
        "episode (SR and OSR become the fraction of seeds that succeeded), intervals "
        "resampling paths",
        f"{len(excluded)} episodes excluded, not completed by every seed ({n_partial} of them "
        "completed by some seeds)"
        if excluded
        else "every seed completed every episode",
    ]
    row: dict[str, Any] = {"name": name}
    for key in ("variant", "candidate_only"):
        values = {r.get(key) for r in rows}
        row[key] = values.pop() if len(values) == 1 else None
    row.update(
        instructions=mode,
        pooled_from=[r["name"] for r in rows],
        seeds=seeds,
        notes=notes,
        summary=_summary_of_records(records, excluded, n_bootstrap),
        seconds_per_step=seconds / max(1, decisions),
        n_decisions=decisions,
        episodes=records,
    )
    if swaps[0] is not None:
        kept = {str(e["episode_id"]) for e in records}
        donors: dict[str, str] = {}
        skipped: dict[str, str] = {}
        for sw in swaps:
            donors.update({k: v for k, v in sw["donors"].items() if k in kept})
            skipped.update(sw["skipped"])
        row["instruction_swap"] = {**swaps[0], "donors": donors, "skipped": skipped}
    return row


def pool_seed_rows(rows: list[dict[str, Any]], n_bootstrap: int = 1000) -> list[dict[str, Any]]:
    """``--pool-seeds``: one row per configuration trained with several seeds, from its rows
    labelled "<base> s<seed>" (the swapped-instruction ones, "<base> s<seed> (swapped
    instructions)", pooled apart), a group of at least two seeds making a row "<base> (seeds
    0, 1, 2)" (plus the swapped suffix). Its per-episode records are the seeds' mean of every
    metric (SR and OSR become fractions in [0, 1]) on the episodes every seed completed; the
    others are excluded (its notes count them); its summary is `vm.aggregate`'s on those
    records with the path bootstrap (``n_bootstrap`` resamples), its seconds per step the
    seeds' mean weighted by their decisions. It records ``pooled_from`` (the seed rows'
    names), ``seeds`` and the instruction swap settings.

    Returns:
        The pooled rows, in the order of their groups' first rows in ``rows``.

    Raises:
        ValueError: two rows of one seed of a configuration, seeds with different instruction
            swaps, or a pooled name that is already a row's (the messages name
            ``--pool-seeds``).
    """
    n_bootstrap = checks.integer("n_bootstrap", n_bootstrap, minimum=1, wrong_type=ValueError)
    names = {str(r["name"]) for r in rows}
    out = []
    for (base, mode), members in _seed_groups(rows).items():
        seeds = [s for s, _ in members]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup:
            label = f"{base} s{dup[0]}" + (SWAP_SUFFIX if mode == "swapped" else "")
            raise ValueError(
                f"--pool-seeds: expected one row per seed of {base!r} ({mode} instructions), got "
                f"seed {dup[0]} {seeds.count(dup[0])} times (rows named {label!r} from separate "
                "runs; give each checkpoint its own --label)"
            )
        if len(members) < 2:
            continue
        row = _pool_group(base, mode, sorted(members, key=lambda m: m[0]), n_bootstrap)
        if row["name"] in names:
            raise ValueError(
                f"--pool-seeds: the pooled row {row['name']!r} has the name of a merged row"
            )
        out.append(row)
    return out


def merge_reports(
    folders: Sequence[Path | str], n_bootstrap: int = 1000, pool_seeds: bool = False
) -> dict[str, Any]:
    """``vln-eval --merge``: one report from the ``DIR/results.json`` of several runs (same
    episode file), for `write_report`; rows of the same configuration from ``--shard`` runs are
    combined into one (`combine_rows`); every summary is recomputed with the path bootstrap
    (``n_bootstrap`` resamples).

    With ``pool_seeds`` (``--pool-seeds``) the rows of each configuration's training seeds
    ("X s0", "X s1", ...) are pooled (`pool_seed_rows`): the report's ``configurations`` are
    the merged rows followed by the pooled rows, and its ``difference_rows`` name the rows
    `write_report` computes the differences on: the pooled rows, then the rows that were not
    pooled (without a seed, or a configuration's only seed), so the first pooled
    true-instruction row is the paired baseline.

    Raises:
        FileNotFoundError: a folder without results.json.
        ValueError: a results.json that is not vln-eval's or holds pooled rows (a merged report
            of ``--pool-seeds``: merge its sources instead), runs on different episode files, or
            shards of one configuration with different instruction swaps (the messages name
            ``--merge``); seed rows that cannot be pooled (`pool_seed_rows`).
    """
    rows: list[dict[str, Any]] = []
    sources, n_eps, notes, seconds = set(), set(), [], 0.0
    for d in folders:
        path = Path(d) / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"--merge: expected {path} (a vln-eval output), not found")
        try:
            rep = json.loads(path.read_text())
            shard = rep.get("shard")
            rows.extend(dict(r, _shard=shard) for r in rep["configurations"])
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ValueError(f"--merge: {path} is not a vln-eval results.json ({exc})") from exc
        pooled = [r["name"] for r in rep["configurations"] if "pooled_from" in r]
        if pooled:
            raise ValueError(
                f"--merge: {path} holds rows pooled over seeds ({', '.join(pooled)}); merge the "
                "per-seed reports they were pooled from instead"
            )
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
    source = next(iter(sources))
    file_paths: dict[str, tuple[str, int]] = {}
    if any(_record_path(e) is None for r in rows for e in r["episodes"]):
        file_paths = _episode_paths(source)  # reports written before the path bootstrap
    groups: dict[Any, list[dict[str, Any]]] = {}  # shards of one configuration go together
    for k, r in enumerate(rows):
        key = ("shard", r["name"]) if r.pop("_shard") is not None else ("run", k)
        groups.setdefault(key, []).append(r)
    rows = [combine_rows(g, n_bootstrap, file_paths) for g in groups.values()]
    for r in rows:
        if r["summary"]["bootstrap_unit"] != "path":
            notes.append(
                f"{r['name']}: its episodes' paths are neither in its report nor in {source}: "
                "its intervals resample episodes, not paths"
            )
    difference_rows = None
    if pool_seeds:
        pooled = pool_seed_rows(rows, n_bootstrap)
        in_pool = {n for p in pooled for n in p["pooled_from"]}
        difference_rows = [p["name"] for p in pooled]
        difference_rows += [r["name"] for r in rows if r["name"] not in in_pool]
        notes.extend(_pool_notes(rows, pooled))
        rows = rows + pooled
    notes = list(dict.fromkeys(notes))
    modes = sorted({_instructions(r) for r in rows})
    report = {
        "episodes_file": source,
        "n_episodes": max(n_eps),
        "merged_from": [str(d) for d in folders],
        "bootstrap_unit": "path"
        if all(r["summary"]["bootstrap_unit"] == "path" for r in rows)
        else "mixed",
        "instructions": modes[0] if len(modes) == 1 else "both",
        "notes": notes,
        "configurations": rows,
        "seconds": seconds,
    }
    if difference_rows is not None:
        report["difference_rows"] = list(dict.fromkeys(difference_rows))
    return report


def _pool_notes(rows: list[dict[str, Any]], pooled: list[dict[str, Any]]) -> list[str]:
    """The report notes of ``--pool-seeds``: what was pooled, seed rows left alone, and
    configurations whose true and swapped rows pool different seeds (not paired)."""
    notes = [
        f"--pool-seeds: {len(pooled)} pooled rows (the seeds' mean per episode); paired and "
        "instruction differences use the pooled rows and the rows without seeds"
    ]
    seeds_of: dict[tuple[str, str], list[int]] = {}
    for (base, mode), members in _seed_groups(rows).items():
        seeds_of[(base, mode)] = sorted(s for s, _ in members)
        if len(members) == 1:
            notes.append(
                f"--pool-seeds: {members[0][1]['name']!r} is the only seed of {base!r} "
                f"({mode} instructions): not pooled"
            )
    for (base, mode), seeds in seeds_of.items():
        other = seeds_of.get((base, "true"))
        if mode == "swapped" and other is not None and other != seeds and len(seeds) > 1:
            notes.append(
                f"--pool-seeds: {base!r} has seeds {other} with true and {seeds} with swapped "
                "instructions: its pooled rows are not paired (swapped minus true)"
            )
    return notes
