"""Command line: generate the synthetic episode splits to R2R-CE files.

Example::

    python -m vln_policy.episodes.make_dataset --out assets/episodes --splits val_unseen

writes ``<out>/<split>.json.gz``, ``<out>/<split>_gt.json.gz``, the house specs of the split
(``<out>/houses/house_s<seed>_r<n>.json``; meshes are rebuilt from them) and
``<out>/<split>_manifest.json`` (config, house seeds, statistics, versions).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, TypeVar

import tyro

from hnr_taichi import checks
from hnr_taichi.cli import run_command
from hnr_taichi.files import atomic_write_bytes
from hnr_taichi.provenance import git_revision, read_versions
from hnr_taichi.world import World, generate_house
from vln_policy.episodes.generator import GeneratorConfig, generate_split, house_name
from vln_policy.episodes.r2r import write_episodes, write_ground_truth

logger = logging.getLogger(__name__)

Split = Literal["train", "val_seen", "val_unseen"]
SPLITS: tuple[Split, ...] = ("train", "val_seen", "val_unseen")
C = TypeVar("C")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Which houses each split uses."""

    n_rooms: int = 6  # rooms per generated house
    train_house_seed: int = 100  # first seed of the train houses (train and val_seen)
    n_train_houses: int = 8  # number of train houses
    val_unseen_house_seed: int = 1000  # first seed of the held-out houses
    n_val_unseen_houses: int = 4  # number of held-out houses

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            object.__setattr__(self, f.name, checks.integer(f.name, getattr(self, f.name)))
        for name in ("n_train_houses", "n_val_unseen_houses"):
            checks.integer(name, getattr(self, name), minimum=1)
        checks.integer("n_rooms", self.n_rooms, minimum=2, maximum=8)
        if set(self.house_seeds("train")) & set(self.house_seeds("val_unseen")):
            raise ValueError(
                "val_unseen_house_seed: expected held-out seeds disjoint from the train seeds "
                f"{self.train_house_seed}..{self.train_house_seed + self.n_train_houses - 1}, "
                f"got {self.val_unseen_house_seed}"
            )

    def house_seeds(self, split: str) -> list[int]:
        if split in ("train", "val_seen"):
            return list(range(self.train_house_seed, self.train_house_seed + self.n_train_houses))
        if split == "val_unseen":
            s = self.val_unseen_house_seed
            return list(range(s, s + self.n_val_unseen_houses))
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")


@dataclasses.dataclass(frozen=True)
class MakeEpisodesCommand(DatasetConfig, GeneratorConfig):
    """The options of ``vln-make-episodes``: every `GeneratorConfig` and `DatasetConfig` field
    (``--paths-per-house``, ``--n-rooms``, ...) and the job's own; checked by building both."""

    out: Path = Path("data/episodes")  # output folder
    splits: tuple[Split, ...] = SPLITS  # splits to generate (space-separated)
    quiet: tyro.conf.FlagCreatePairsOff[bool] = False  # no progress output
    workers: int = 1  # houses generated in parallel (processes)
    house_cache: Path | None = None  # finished houses kept for a rerun (None: OUT/.houses_cache)

    def __post_init__(self) -> None:
        self.generator_config()
        self.dataset_config()
        if not self.splits or not set(self.splits) <= set(SPLITS):
            raise ValueError(f"splits: expected one or more of {SPLITS}, got {self.splits!r}")
        checks.integer("workers", self.workers, minimum=1, wrong_type=ValueError)

    def generator_config(self) -> GeneratorConfig:
        return _fields_of(self, GeneratorConfig)

    def dataset_config(self) -> DatasetConfig:
        return _fields_of(self, DatasetConfig)


def _fields_of(cmd: MakeEpisodesCommand, cls: type[C]) -> C:
    return cls(**{f.name: getattr(cmd, f.name) for f in dataclasses.fields(cls)})


def run(cmd: MakeEpisodesCommand, argv: Sequence[str] | None = None) -> None:
    """Generate the splits of ``cmd`` (``argv``: the command line, for the manifests)."""
    gcfg, dcfg = cmd.generator_config(), cmd.dataset_config()
    out = Path(cmd.out)
    houses_dir = out / "houses"
    for split in cmd.splits:
        t0 = time.perf_counter()
        seeds = dcfg.house_seeds(split)
        worlds = []
        for s in seeds:
            spec = generate_house(s, dcfg.n_rooms)
            name = house_name(s, dcfg.n_rooms)
            houses_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(houses_dir / f"{name}.json", spec.to_json().encode())
            worlds.append(World.from_spec(spec, name=name))

        def progress(name: str, n: int, split: str = split) -> None:
            if not cmd.quiet:
                print(f"[{split}] {name}: {n} paths", flush=True)

        result = generate_split(
            worlds,
            gcfg,
            split,
            seeds,
            progress,
            workers=cmd.workers,
            cache_dir=Path(cmd.house_cache or out / ".houses_cache") / split,
        )
        for path in (
            write_episodes(out / f"{split}.json.gz", result.episodes),
            write_ground_truth(out / f"{split}_gt.json.gz", result.ground_truth),
        ):
            path.chmod(0o644)  # the atomic writer's temporary files are private (0600)
        stats = result.stats()
        stats["seconds"] = round(time.perf_counter() - t0, 1)
        manifest = {
            "split": split,
            "command": "python -m vln_policy.episodes.make_dataset "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            "generator_config": dataclasses.asdict(gcfg),
            "dataset_config": dataclasses.asdict(dcfg),
            "house_seeds": seeds,
            "scenes": [w.name for w in worlds],
            "stats": stats,
            "versions": read_versions(),
            "git_revision": git_revision(),
        }
        atomic_write_bytes(
            out / f"{split}_manifest.json", (json.dumps(manifest, indent=1) + "\n").encode()
        )
        print(f"[{split}] {json.dumps(stats)}")


def main(argv: Sequence[str] | None = None) -> int:
    """Generate the requested splits; returns the exit status (0 done, 2 a bad command line,
    1 the job could not run)."""

    def work(cmd: MakeEpisodesCommand) -> None:
        logging.basicConfig(level=logging.WARNING if cmd.quiet else logging.INFO)
        run(cmd, argv)

    return run_command(
        "vln-make-episodes",
        MakeEpisodesCommand,
        work,
        argv,
        description="Generate the synthetic episode splits to R2R-CE files.",
    )


if __name__ == "__main__":
    raise SystemExit(main())
