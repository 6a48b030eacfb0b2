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

Training seeds: label the run of each seed's checkpoint "<configuration> s<seed>" (e.g.
``--label "single_view s0"``) and merge with ``--pool-seeds``: the report keeps the per-seed
rows and adds one row "<configuration> (seeds 0, 1, 2)" per configuration with two or more
seeds, every metric the seeds' mean per episode (SR a fraction of seeds), on the episodes
every seed completed, its intervals resampling paths. Paired differences and swapped minus
true are computed on the pooled rows (and on rows without seeds, e.g. a baseline run once):
the first pooled true-instruction row is the baseline.

Examples::

    vln-eval --limit 20
    vln-eval --variants single_view gt_lookahead --lookahead-ablation --out outputs/eval
    vln-eval --variants single_view --out outputs/eval_sv &
    vln-eval --variants hnr_lookahead --out outputs/eval_hnr
    vln-eval --merge outputs/eval_sv outputs/eval_hnr --out outputs/eval
    vln-eval --variants single_view --instructions swapped --out outputs/eval_sv_swapped
    vln-eval --merge outputs/eval_sv outputs/eval_sv_swapped --out outputs/eval_instructions
    vln-eval --variants single_view --policy ckpt_s0.pt --label "single_view s0" \
        --instructions both --out outputs/eval_sv_s0
    vln-eval --merge outputs/eval_sv_s0 outputs/eval_sv_s1 outputs/eval_sv_s2 \
        outputs/eval_gt_s0 outputs/eval_gt_s1 outputs/eval_gt_s2 --pool-seeds \
        --out outputs/eval_pooled
    vln-eval --episodes mine.json.gz --scenes-dir my_meshes/ --up y --variants single_view

Episode files from elsewhere: ``--scenes-dir`` loads each episode's scene from a folder of mesh
files (``<scene>.glb``, .gltf, .obj, .ply; ``--up`` gives their up axis, auto by default). The
nDTW reference is the dense ground-truth file (``--ground-truth``, default
``<episodes>_gt.json.gz`` beside the episode file); episodes without one get the reference
VLN-CE's ground truth is built from, the agent's walk along the geodesic path through the
reference points at its forward step (the generator's construction of the shipped files).

This module holds the command line (`EvalConfig`, `main`, `evaluate`): it turns the options
into configurations and calls `vln_policy.evaluation`, which runs them and holds the paired
statistics, the tables and the merging (their names are re-exported here).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import tyro

from hnr_taichi import checks
from hnr_taichi.cli import CommandLineError, run_command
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
)
from vln_policy.evaluation import (
    PAIRED_METRICS,
    SWAP_SUFFIX,
    RunSpec,
    _base_name,  # noqa: F401 - this module's old names of the library's helpers
    _diff_lines,  # noqa: F401
    _episode_paths,  # noqa: F401
    _instructions,  # noqa: F401
    _paired,  # noqa: F401
    _paths_of,  # noqa: F401
    _record_path,  # noqa: F401
    _swapped_episodes,  # noqa: F401
    combine_rows,
    display_order,
    instruction_differences,
    instruction_table,
    is_skipped,
    markdown_table,
    merge_reports,
    paired_differences,
    paired_table,
    pool_seed_rows,
    run_configuration,
    select_episodes,
    write_report,
)

# the names the merging and report functions had here before they moved to the library
_combine_rows = combine_rows
_is_skipped = is_skipped
_write_report = write_report

__all__ = [
    "EvalConfig",
    "evaluate",
    "main",
    # re-exported from vln_policy.evaluation
    "PAIRED_METRICS",
    "SWAP_SUFFIX",
    "RunSpec",
    "display_order",
    "instruction_differences",
    "instruction_table",
    "markdown_table",
    "paired_differences",
    "paired_table",
    "pool_seed_rows",
]

PROG = "vln-eval"

InstructionMode = Literal["true", "swapped", "both"]
"""``--instructions``: each episode's own instruction, another path's, or both runs."""

INSTRUCTION_MODES = get_args(InstructionMode)

LABELS = {
    "single_view": "single-view candidates (no lookahead)",
    "hnr_lookahead": "HNR lookahead",
    "gt_lookahead": "ground-truth lookahead",
}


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
    DIR/results.json into one report (no episode is run). Training seeds: with --pool-seeds
    the merge pools the rows labelled "X s0", "X s1", ... into "X (seeds 0, 1)" (the seeds'
    mean per episode) and computes the differences on the pooled rows.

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
    target_ablation: Flag = False  # also assets/policy/v2/policy_<variant>_hard_s0.pt (hard target)
    label: str | None = None  # row label of the (single) configuration
    instructions: InstructionMode = "true"  # own instructions, another path's, or both runs
    swap_seed: int = 0  # seed of the donor choice (swapped instructions)
    swap_min_goal_distance: Metres = DEFAULT_MIN_GOAL_DISTANCE  # donor goal > M m away (straight)
    n_bootstrap: int = 1000  # bootstrap resamples (of paths)
    merge: Folders = None  # merge the DIR/results.json of earlier runs (no episode is run)
    pool_seeds: Flag = False  # with --merge: pool rows "X s0", "X s1", ... per episode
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
        elif self.pool_seeds:
            raise ValueError(
                "--pool-seeds: expected --merge DIR ... (it pools the seed rows of earlier "
                "runs), got no --merge"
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
            hard = ASSETS / "policy" / "v2" / f"policy_{v}_hard_s0.pt"
            if hard.is_file():
                specs.append(RunSpec(f"{LABELS[v]}, hard target", v, hard, args.candidate_only))
            else:
                notes.append(
                    f"hard-target row of {v} skipped: {hard} is missing (train it with "
                    f"vln-train policy --variant {v} --target hard)"
                )
    return specs, notes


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
    """`run_configuration` of ``spec`` with the models ``args`` load for it."""
    setup = args.load(spec.variant, policy=spec.policy, candidate_only=spec.candidate_only)
    return run_configuration(
        spec,
        setup,
        episodes,
        gts,
        worlds,
        episodes_file=args.episodes,
        batch_size=args.batch_size,
        n_bootstrap=args.n_bootstrap,
        bar=bar,
        swap=swap,
        lookup=lookup,
    )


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
    episodes, n_selected = select_episodes(eps, args.episode_ids, args.limit, args.shard_index)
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
            what = "skipped" if is_skipped(f["reason"]) else "failed"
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
        "max_decisions": args.max_decisions,  # None: each policy's own (rows' max_decisions)
        "notes": notes,
        "configurations": rows,
        "seconds": time.perf_counter() - t0,
    }
    write_report(args.out, report, args.episodes.name, args.n_bootstrap)
    return 0


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard: expected I/N with integers, got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise ValueError(f"--shard: expected I/N with 0 <= I < N, got {text!r}")
    return i, n


def _merge(args: EvalConfig) -> int:
    """``--merge``: `merge_reports` of the ``--merge`` folders, written to ``--out``."""
    report = merge_reports(args.merge, args.n_bootstrap, pool_seeds=args.pool_seeds)
    source = Path(str(report["episodes_file"])).name
    write_report(args.out, report, source, args.n_bootstrap)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
