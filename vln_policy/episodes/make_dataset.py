"""Command line: generate the synthetic episode splits to R2R-CE files.

Example::

    python -m vln_policy.episodes.make_dataset --out assets/episodes --splits val_unseen

writes ``<out>/<split>.json.gz``, ``<out>/<split>_gt.json.gz``, the house specs of the split
(``<out>/houses/house_s<seed>_r<n>.json``; meshes are rebuilt from them) and
``<out>/<split>_manifest.json`` (config, house seeds, statistics, versions).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from hnr_taichi.files import atomic_write_bytes
from hnr_taichi.provenance import git_revision, read_versions
from hnr_taichi.world import World, generate_house
from vln_policy.episodes.generator import GeneratorConfig, generate_split, house_name
from vln_policy.episodes.r2r import write_episodes, write_ground_truth

logger = logging.getLogger(__name__)

SPLITS = ("train", "val_seen", "val_unseen")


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
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{f.name}: expected an int, got {v!r}")
        for name in ("n_train_houses", "n_val_unseen_houses"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if not 2 <= self.n_rooms <= 8:
            raise ValueError(f"n_rooms: expected 2 to 8, got {self.n_rooms}")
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


def _add_fields(parser: argparse.ArgumentParser, cls: type) -> None:
    for f in dataclasses.fields(cls):
        if f.name in ("stop_distance", "templates"):
            continue
        default = f.default
        if isinstance(default, bool):
            parser.add_argument(
                "--" + f.name.replace("_", "-"),
                action=argparse.BooleanOptionalAction,
                default=default,
                dest=f.name,
            )
            continue
        parser.add_argument(
            "--" + f.name.replace("_", "-"), type=type(default), default=default, dest=f.name
        )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="make-episodes", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("data/episodes"), help="output folder")
    p.add_argument("--splits", nargs="+", choices=SPLITS, default=list(SPLITS))
    p.add_argument("--templates", type=str, default=None, help="instruction template JSON")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--workers", type=int, default=1, help="houses generated in parallel")
    p.add_argument(
        "--house-cache",
        type=Path,
        default=None,
        help="folder that keeps each finished house's paths (default: OUT/.houses_cache); a "
        "killed run started again with the same arguments resumes from the houses it had",
    )
    _add_fields(p, GeneratorConfig)
    _add_fields(p, DatasetConfig)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Generate the requested splits; returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO)
    gfields = {f.name for f in dataclasses.fields(GeneratorConfig)}
    dfields = {f.name for f in dataclasses.fields(DatasetConfig)}
    kw = vars(args)
    try:
        gcfg = GeneratorConfig(**{k: kw[k] for k in gfields if k in kw})
        dcfg = DatasetConfig(**{k: kw[k] for k in dfields})
    except (TypeError, ValueError) as exc:
        print(f"make-episodes: error: {exc}", file=sys.stderr)
        return 2
    out: Path = args.out
    houses_dir = out / "houses"
    for split in args.splits:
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
            if not args.quiet:
                print(f"[{split}] {name}: {n} paths", flush=True)

        try:
            result = generate_split(
                worlds,
                gcfg,
                split,
                seeds,
                progress,
                workers=args.workers,
                cache_dir=(args.house_cache or out / ".houses_cache") / split,
            )
        except ValueError as exc:
            print(f"make-episodes: error: {exc}", file=sys.stderr)
            return 2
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
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
