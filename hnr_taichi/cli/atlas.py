"""``hnr-atlas``: build the feature atlas (what training consumes) for a set of houses.

For every house an entry of CLIP view embeddings, grid features, lifting depth and RGB-D branch
data at a lattice of navigable points x 24 headings (see ``hnr_taichi.atlas``), in parallel over
houses, incrementally (complete, valid entries are kept; a killed build resumes; corrupted or
stale entries are rebuilt). Prints a JSON summary (build time, size on disk, lattice points and
views per house, snapping errors of random navigable poses) and writes it to
``<out>/summary.json``. Training may read the atlas; evaluation never does.

Examples::

    hnr-atlas --seeds 2000-2063 --n-rooms 4 --out runs/atlas --workers 2
    hnr-atlas --houses assets/houses/house_s0_r3.json --spacing 0.75 --out runs/atlas
    hnr-atlas --seeds 2000-2007 --on-stale refuse     # fail on entries of another house / CLIP
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hnr_taichi import checks
from hnr_taichi.atlas import (
    AtlasConfig,
    AtlasEntryError,
    AtlasHouse,
    HouseBuildResult,
    build_atlas,
    clip_provenance,
    parse_seeds,
)
from hnr_taichi.cli import CommandLineError, run_command
from hnr_taichi.files import atomic_write_json
from hnr_taichi.provenance import git_revision, read_versions

__all__ = ["AtlasCommand", "main", "run"]

logger = logging.getLogger(__name__)

SUMMARY_NAME = "summary.json"


@dataclass(frozen=True)
class AtlasCommand(AtlasConfig):
    """Settings of ``hnr-atlas``: the atlas settings (:class:`AtlasConfig`) and the job."""

    out: str = "runs/atlas"  # atlas folder: one entry per house and summary.json
    seeds: str = "2000-2007"  # generated houses: "2000-2063", "2000,2005", or "" for none
    n_rooms: int = 4  # rooms of the generated houses (2 to 8)
    houses: tuple[str, ...] = ()  # house spec .json / mesh files to build as well
    up: str = "auto"  # up axis of the mesh files in houses (auto, z, y, -y, ...)
    workers: int = 1  # worker processes (spawn), one house each at a time
    on_stale: str = "rebuild"  # an entry of another house / CLIP / settings: rebuild or refuse
    snap_samples: int = 2000  # random navigable poses per house for the snapping errors (0: none)
    snap_seed: int = 0  # seed of those poses
    progress: bool = True  # progress bar over houses on stderr

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.text("out", self.out, what="a folder path", wrong_type=ValueError)
        parse_seeds(self.seeds)
        checks.integer("n_rooms", self.n_rooms, minimum=2, maximum=8, wrong_type=ValueError)
        checks.integer("workers", self.workers, minimum=1, wrong_type=ValueError)
        if self.on_stale not in ("rebuild", "refuse"):  # the message a test pins
            raise ValueError(f"on_stale: expected 'rebuild' or 'refuse', got {self.on_stale!r}")
        checks.integer("snap_samples", self.snap_samples, minimum=0, wrong_type=ValueError)
        if not self.house_list():
            raise ValueError(
                f"seeds, houses: expected at least one house, got seeds={self.seeds!r} and "
                f"houses={list(self.houses)}"
            )

    def atlas_config(self) -> AtlasConfig:
        """The atlas settings of this command."""
        names = [f.name for f in dataclasses.fields(AtlasConfig)]
        return AtlasConfig(**{k: getattr(self, k) for k in names})

    def house_list(self) -> list[AtlasHouse]:
        """The generated houses of ``seeds`` and the files of ``houses``."""
        out = [AtlasHouse(seed=s, n_rooms=self.n_rooms) for s in parse_seeds(self.seeds)]
        return out + [
            AtlasHouse(path=p, up="auto" if p.endswith(".json") else self.up) for p in self.houses
        ]


def _summary(cmd: AtlasCommand, results: list[HouseBuildResult], wall: float) -> dict[str, Any]:
    houses = []
    for r in results:
        row = r.to_dict()
        row["megabytes"] = r.bytes / 1e6
        houses.append(row)
    total_bytes = sum(r.bytes for r in results)
    n = max(1, len(results))
    snaps = [r.snap for r in results if r.snap]
    summary: dict[str, Any] = {
        "out": cmd.out,
        "n_houses": len(results),
        "statuses": {
            s: sum(r.status == s for r in results) for s in ("built", "rebuilt", "skipped")
        },
        "wall_seconds": wall,
        "total_megabytes": total_bytes / 1e6,
        "mean_megabytes_per_house": total_bytes / 1e6 / n,
        "mean_build_seconds_per_house": sum(r.build_seconds for r in results) / n,
        "n_points": sum(r.n_points for r in results),
        "n_views": sum(r.n_views for r in results),
        "houses": houses,
    }
    if snaps:
        summary["snap"] = {
            "position_error_m": {
                "mean": sum(s["position_error_m"]["mean"] for s in snaps) / len(snaps),
                "p95_max_over_houses": max(s["position_error_m"]["p95"] for s in snaps),
                "max": max(s["position_error_m"]["max"] for s in snaps),
            },
            "heading_error_deg": {
                "mean": sum(s["heading_error_deg"]["mean"] for s in snaps) / len(snaps),
                "max": max(s["heading_error_deg"]["max"] for s in snaps),
            },
        }
    summary.update(
        config=dataclasses.asdict(cmd),
        versions=read_versions(),
        git_revision=git_revision(),
        argv=sys.argv,
        created=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    )
    return summary


def run(cmd: AtlasCommand) -> dict[str, Any]:
    """Build the atlas of ``cmd`` and write ``<out>/summary.json``; returns the summary."""
    import torch

    torch.set_num_threads(1)
    houses = cmd.house_list()
    cfg = cmd.atlas_config()
    bar = None
    if cmd.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(houses), desc="hnr-atlas", unit="house", dynamic_ncols=True)

    def progress(result: HouseBuildResult) -> None:
        if bar is not None:
            bar.set_postfix(house=result.key, status=result.status, refresh=False)
            bar.update(1)

    start = time.perf_counter()
    try:
        results = build_atlas(
            houses,
            cfg,
            cmd.out,
            workers=cmd.workers,
            on_stale=cmd.on_stale,
            snap_samples=cmd.snap_samples,
            snap_seed=cmd.snap_seed,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
    summary = _summary(cmd, results, time.perf_counter() - start)
    summary["clip"] = clip_provenance(cfg.clip, seed=cfg.clip_seed)
    atomic_write_json(Path(cmd.out) / SUMMARY_NAME, summary, indent=1)
    return summary


def _work(cmd: AtlasCommand) -> dict[str, Any]:
    """`main`'s work: build, print the summary as JSON; returns it."""
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )
    try:
        summary = run(cmd)
    except AtlasEntryError as exc:
        if exc.reason != "stale" or cmd.on_stale != "refuse":
            raise
        # --on-stale refuse turned a stale entry into a refusal of this command line: status 2
        raise CommandLineError(str(exc)) from exc
    except FileNotFoundError:
        raise
    except (RuntimeError, OSError) as exc:  # a worker that failed, a folder it cannot write
        raise ValueError(str(exc)) from exc
    print(json.dumps(summary, indent=1))
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point (options generated from :class:`AtlasCommand`); returns the exit
    status: 0; 2 with one line for a bad value (or a stale entry under ``--on-stale refuse``);
    1 with one line for a build that could not run (a missing house file, ...)."""
    return run_command("hnr-atlas", AtlasCommand, _work, argv, description=__doc__)


if __name__ == "__main__":
    sys.exit(main())
