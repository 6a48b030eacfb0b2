"""``vln-eval``: the comparison of candidate representations on the shipped val_unseen set.

For each configuration (single-view, HNR lookahead, ground-truth lookahead; optionally the
candidate-only scoring of the lookahead variants and the hard-target checkpoints) it runs the
episodes with `LookaheadAgent` and reports TL, NE, OSR, SR, SPL, nDTW, SDTW with 95 %
percentile-bootstrap intervals and the seconds per navigation step, as ``results.json`` and a
markdown table ``results.md``. An episode that cannot be run (a missing id, a start that is not
navigable, an unreachable goal, an error inside the episode) is reported as failed and
excluded; the others go on.

Every interval resamples *paths*, not episodes: the paraphrased instructions of one path
(episodes sharing ``(scene_id, trajectory_id)``) share their outcome, so the path is the unit
of independence (``"bootstrap_unit": "path"`` and ``"n_paths"`` in every summary and paired
difference). Paired differences resample the same paths in both configurations.

Instruction use: ``--instructions swapped`` runs each configuration with every episode given
another path's instruction from the same house (`vln_policy.episodes.swap`: a donor path
whose goal lies more than ``--swap-min-goal-distance`` m, straight line, from the episode's
goal; seeded by ``--swap-seed``); the row is labelled "<configuration> (swapped
instructions)" and records the episode -> donor mapping. ``--instructions both`` runs each
configuration both ways. Episodes without a donor are reported as skipped. The report pairs
every swapped row with the true row of the same configuration (swapped minus true, the same
episodes and paths).

Configurations can run in separate processes (one per core) and be merged afterwards:
``--merge DIR ...`` reads each ``DIR/results.json``, writes one table and adds paired
differences (the same episodes, resampled together) of every configuration against the
first one with the same instructions, and swapped minus true for every configuration run
both ways.

Examples::

    vln-eval --limit 20
    vln-eval --variants single_view gt_lookahead --lookahead-ablation --out outputs/eval
    vln-eval --variants single_view --out outputs/eval_sv &
    vln-eval --variants hnr_lookahead --out outputs/eval_hnr
    vln-eval --merge outputs/eval_sv outputs/eval_hnr --out outputs/eval
    vln-eval --variants single_view --instructions swapped --out outputs/eval_sv_swapped
    vln-eval --merge outputs/eval_sv outputs/eval_sv_swapped --out outputs/eval_instructions
    vln-eval --episodes mine.json.gz --scenes-dir my_meshes/ --up y --variants single_view

Episode files from elsewhere: ``--scenes-dir`` loads each episode's scene from a folder of mesh
files (``<scene>.glb``, .gltf, .obj, .ply; ``--up`` gives their up axis, auto by default). The
nDTW reference is the dense ground-truth file (``--ground-truth``, default
``<episodes>_gt.json.gz`` beside the episode file); episodes without one get the reference
VLN-CE's ground truth is built from, the agent's walk along the geodesic path through the
reference points at its forward step (the generator's construction of the shipped files).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import tyro

from hnr_taichi import checks
from hnr_taichi.cli import CommandLineError, run_command
from vln_policy import metrics as vm
from vln_policy.agent import VARIANTS
from vln_policy.cli.common import ASSETS, Flag, ModelOptions, Variant
from vln_policy.cli.scenes import References, SceneOptions, SceneWorlds, find_ground_truth
from vln_policy.episodes.r2r import Episode
from vln_policy.episodes.swap import (
    DEFAULT_MIN_GOAL_DISTANCE,
    InstructionSwap,
    SwapConfig,
    path_key,
    swap_instructions,
    swapped_episode,
)

__all__ = [
    "EvalConfig",
    "evaluate",
    "main",
    "markdown_table",
    "paired_differences",
    "instruction_differences",
]

logger = logging.getLogger(__name__)

PROG = "vln-eval"

InstructionMode = Literal["true", "swapped", "both"]
"""``--instructions``: each episode's own instruction, another path's, or both runs."""

INSTRUCTION_MODES = get_args(InstructionMode)

SWAP_SUFFIX = " (swapped instructions)"
"""Appended to the label of a configuration run with swapped instructions."""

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
    instructions: str = "true"  # "true": the episode's own instruction; "swapped": a donor's

    def __post_init__(self) -> None:
        checks.one_of("instructions", self.instructions, ("true", "swapped"))


Metres = Annotated[float, tyro.conf.arg(metavar="M")]
"""A distance option in metres, shown as ``--option M``."""

Shard = Annotated[str | None, tyro.conf.arg(metavar="I/N")]
"""``--shard I/N``: this process's share of the episodes."""

Folders = Annotated[tuple[Path, ...] | None, tyro.conf.arg(metavar="DIR [DIR ...]")]
"""Folders, shown as ``--option DIR [DIR ...]``."""


@dataclass(frozen=True)
class EvalConfig(ModelOptions, SceneOptions):
    """Compare candidate representations on an episode set.

    Runs every configuration on the episodes and writes OUT/results.json, OUT/results.md and
    OUT/results.png: TL, NE, OSR, SR, SPL, nDTW, SDTW with 95 % path-bootstrap intervals, the
    seconds per step, and paired differences against the first configuration. Episodes that
    cannot run are reported as failed and excluded.

    Parallel runs: --shard I/N runs every N-th episode; --merge DIR ... combines earlier runs'
    DIR/results.json into one report (no episode is run).

    Instruction use: --instructions swapped gives every episode another path's instruction from
    the same house (the row label gets "(swapped instructions)"); both runs each configuration
    both ways and reports swapped minus true.
    """

    variants: tuple[Variant, ...] = VARIANTS  # variants to run
    episode_ids: tuple[str, ...] | None = None  # only these episode ids
    limit: int | None = None  # only the first N episodes
    shard: Shard = None  # only the episodes k with k % N == I (after --limit)
    batch_size: int = 4  # episodes run in lock-step
    lookahead_ablation: Flag = False  # also the lookahead variants with candidate scores only
    target_ablation: Flag = False  # also the hard-target assets/policy/policy_<variant>_hard.pt
    label: str | None = None  # row label of the (single) configuration
    instructions: InstructionMode = "true"  # own instructions, another path's, or both runs
    swap_seed: int = 0  # seed of the donor choice (swapped instructions)
    swap_min_goal_distance: Metres = DEFAULT_MIN_GOAL_DISTANCE  # donor goal > M m away (straight)
    n_bootstrap: int = 1000  # bootstrap resamples (of paths)
    merge: Folders = None  # merge the DIR/results.json of earlier runs (no episode is run)
    out: Path = Path("outputs/eval")  # output folder
    quiet: Flag = False  # no progress bar
    verbose: Annotated[Flag, tyro.conf.arg(aliases=("-v",))] = False  # debug logging

    def __post_init__(self) -> None:
        SceneOptions.__post_init__(self)
        ModelOptions.__post_init__(self)
        if not self.variants or any(v not in VARIANTS for v in self.variants):
            raise ValueError(
                f"--variants: expected one or more of {VARIANTS}, got {self.variants!r}"
            )
        if self.episode_ids is not None and not self.episode_ids:
            raise ValueError("--episode-ids: expected at least one episode id, got none")
        for name, value in (
            ("--limit", self.limit),
            ("--batch-size", self.batch_size),
            ("--n-bootstrap", self.n_bootstrap),
        ):
            if value is not None:
                checks.integer(name, value, minimum=1, wrong_type=ValueError)
        if self.shard is not None:
            _parse_shard(self.shard)
        checks.one_of("--instructions", self.instructions, INSTRUCTION_MODES)
        self.swap_config()
        if self.label is not None:
            if not self.label.strip():
                raise ValueError(f"--label: expected a row label, got {self.label!r}")
            lookahead = [v for v in self.variants if v != "single_view"]
            if len(self.variants) != 1 or (self.lookahead_ablation and lookahead):
                raise ValueError(
                    "--label: expected one configuration to label (one of --variants, no "
                    f"--lookahead-ablation of a lookahead variant), got --variants "
                    f"{' '.join(self.variants)}"
                    + (" with --lookahead-ablation" if self.lookahead_ablation else "")
                )
        if self.merge is not None:
            if not self.merge:
                raise ValueError("--merge: expected at least one vln-eval output folder, got none")
            for d in self.merge:
                if not (Path(d) / "results.json").is_file():
                    raise ValueError(
                        f"--merge: expected {Path(d) / 'results.json'} (a vln-eval output), "
                        "not found"
                    )

    def swap_config(self) -> SwapConfig:
        """`SwapConfig` from ``--swap-seed`` and ``--swap-min-goal-distance`` (errors name the
        option)."""
        try:
            return SwapConfig(seed=self.swap_seed, min_goal_distance=self.swap_min_goal_distance)
        except ValueError as exc:
            msg = str(exc)
            for field, option in (
                ("min_goal_distance", "--swap-min-goal-distance"),
                ("seed", "--swap-seed"),
            ):
                if msg.startswith(field + ":"):
                    msg = option + msg[len(field) :]
            raise ValueError(msg) from None

    @property
    def shard_index(self) -> tuple[int, int] | None:
        """``--shard I/N`` as ``(I, N)``; None without it."""
        return None if self.shard is None else _parse_shard(self.shard)


def _specs(args: EvalConfig) -> tuple[list[RunSpec], list[str]]:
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


def _run_spec(
    spec: RunSpec,
    args: EvalConfig,
    episodes,
    gts,
    worlds,
    bar,
    swap: InstructionSwap | None = None,
    lookup=None,
) -> dict[str, Any]:
    from vln_policy.agent import LookaheadAgent
    from vln_policy.env import EnvConfig, VLNEnv

    setup = args.load(spec.variant, policy=spec.policy, candidate_only=spec.candidate_only)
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
            if str(args.episodes) not in msg:
                msg = f"{args.episodes}: {msg}"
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
            if swapped:
                record["instruction_from"] = swap.donors[r.episode_id]
            per_episode.append(record)
            if bar is not None:
                bar.update(1)

    for s in range(0, len(ready), max(1, args.batch_size)):
        run_batch(ready[s : s + args.batch_size])
    summary = vm.aggregate(results, n_bootstrap=args.n_bootstrap, paths=paths)
    row = {
        "name": spec.name,
        "variant": spec.variant,
        "candidate_only": spec.candidate_only,
        "instructions": spec.instructions,
        "policy": str(setup.policy_path) if setup.policy_path else None,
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


def _is_skipped(reason: str) -> bool:
    return reason.startswith("no donor instruction")


def main(argv: Sequence[str] | None = None) -> int:
    """``vln-eval`` (``--help`` lists the options); returns the exit status: 0, 2 for a bad
    command line, 1 for an input that cannot be used (an episode file or a results.json that
    cannot be read), each with one line on stderr."""
    return run_command(PROG, EvalConfig, evaluate, argv)


def evaluate(cfg: EvalConfig) -> int:
    """The evaluation of ``cfg`` (or the merge of ``cfg.merge``); writes the report to
    ``cfg.out`` and returns 0."""
    logging.basicConfig(
        level=logging.DEBUG if cfg.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if cfg.merge is not None:
        return _merge(cfg)
    return _main(cfg)


def _main(args: EvalConfig) -> int:
    import hnr_taichi
    from vln_policy.episodes import read_episodes, read_ground_truth

    modes = ["true", "swapped"] if args.instructions == "both" else [args.instructions]
    swap_cfg = args.swap_config() if "swapped" in modes else None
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
    if args.shard_index is not None:
        i, n = args.shard_index
        episodes = episodes[i::n]
    # donors come from the whole file, so every shard and subset sees the same mapping
    swap = swap_instructions(eps, swap_cfg) if swap_cfg is not None else None
    gt_path = find_ground_truth(args.episodes, args.ground_truth)
    gts = References(read_ground_truth(gt_path) if gt_path is not None else None)
    worlds = SceneWorlds(args.houses_dir, args.scenes_dir, args.up_axis, args.episodes)
    specs, notes = _specs(args)
    notes.append(gts.note(gt_path, args.episodes))
    if args.label is not None:
        if len(specs) != 1:  # a hard-target row of --target-ablation
            raise CommandLineError(
                f"--label: expected one configuration to label, got {len(specs)}: "
                + ", ".join(repr(sp.name) for sp in specs)
            )
        specs = [RunSpec(args.label, specs[0].variant, specs[0].policy, specs[0].candidate_only)]
    specs = [
        dataclasses.replace(sp, name=sp.name + SWAP_SUFFIX, instructions=m)
        if m == "swapped"
        else sp
        for sp in specs
        for m in modes
    ]
    for n in notes:
        print(n)
    rows = []
    for spec in specs:
        bar = None
        if not args.quiet:
            from tqdm import tqdm

            bar = tqdm(total=len(episodes), desc=spec.name[:40], unit="ep")
        row = _run_spec(spec, args, episodes, gts, worlds, bar, swap, eps)
        if bar is not None:
            bar.close()
        rows.append(row)
        for f in row["summary"]["excluded"]:
            what = "skipped" if _is_skipped(f["reason"]) else "failed"
            print(f"[{spec.name}] episode {f['episode_id']} {what}: {f['reason']}")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {
        "episodes_file": str(args.episodes),
        "n_episodes": len(episodes),
        "n_selected": n_selected,
        "n_paths": len({path_key(ep) for ep in episodes if isinstance(ep, Episode)}),
        "bootstrap_unit": "path",
        "instructions": args.instructions,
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
    """``out/results.json``, ``out/results.md`` and the plot ``out/results.png`` (atomic), and
    the table on stdout."""
    from hnr_taichi.files import atomic_write_bytes, atomic_write_json

    rows = report["configurations"]
    report["paired_differences"] = paired_differences(rows, n_bootstrap)
    report["instruction_differences"] = instruction_differences(rows, n_bootstrap)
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


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard: expected I/N with integers, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def _episode_paths(source: object) -> dict[str, tuple[str, int]]:
    """episode_id -> path from an episode file, for reports whose records lack their path;
    empty when the file cannot be read."""
    from vln_policy.episodes import EpisodeFileError, read_episodes

    try:
        eps = read_episodes(str(source), strict=False)
    except (EpisodeFileError, OSError, TypeError):
        return {}
    return {ep.episode_id: path_key(ep) for ep in eps}


def _combine_rows(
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


def _merge(args: EvalConfig) -> int:
    """``--merge``: one report from several runs' results.json (same episode file); rows of
    the same configuration from ``--shard`` runs are combined into one; every summary is
    recomputed with the path bootstrap."""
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
    source = next(iter(sources))
    file_paths: dict[str, tuple[str, int]] = {}
    if any(_record_path(e) is None for r in rows for e in r["episodes"]):
        file_paths = _episode_paths(source)  # reports written before the path bootstrap
    groups: dict[Any, list[dict[str, Any]]] = {}  # shards of one configuration go together
    for k, r in enumerate(rows):
        key = ("shard", r["name"]) if r.pop("_shard") is not None else ("run", k)
        groups.setdefault(key, []).append(r)
    rows = [_combine_rows(g, args.n_bootstrap, file_paths) for g in groups.values()]
    for r in rows:
        if r["summary"]["bootstrap_unit"] != "path":
            notes.append(
                f"{r['name']}: its episodes' paths are neither in its report nor in {source}: "
                "its intervals resample episodes, not paths"
            )
    notes = list(dict.fromkeys(notes))
    modes = sorted({_instructions(r) for r in rows})
    report = {
        "episodes_file": source,
        "n_episodes": max(n_eps),
        "merged_from": [str(d) for d in args.merge],
        "bootstrap_unit": "path"
        if all(r["summary"]["bootstrap_unit"] == "path" for r in rows)
        else "mixed",
        "instructions": modes[0] if len(modes) == 1 else "both",
        "notes": notes,
        "configurations": rows,
        "seconds": seconds,
    }
    _write_report(args.out, report, Path(str(source)).name, args.n_bootstrap)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
