"""``vln-train``: train the lookahead policy (imitation) or the waypoint predictor.

Examples::

    # episodes for training (not shipped): 480 episodes over 8 train houses, ~2 min
    python -m vln_policy.episodes.make_dataset --out runs/vln_data/episodes --splits train
    vln-train policy --variant single_view --out runs/policy_single_view --iterations 200
    torchrun --nproc-per-node 2 -m vln_policy.cli.train policy --out runs/p2   # DDP (gloo)
    vln-train waypoints --out runs/waypoints

Every field of `PolicyTrainConfig` / `WaypointTrainConfig` is an option (``--field-name``;
booleans are ``--field`` / ``--no-field``, tuples take space-separated values, ``None`` is
written ``None``), plus ``-v/--verbose``. Runs continue from ``<out>/checkpoint.pt`` when it
exists; ``--resume`` requires it (a missing checkpoint is an error naming it, exit status 1),
``--no-resume`` starts over. Exit status: 0 done, 2 a bad command line, 1 the job could not run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Sequence
from typing import Annotated, Any

import tyro

from hnr_taichi.cli import run_command
from vln_policy.train import PolicyTrainConfig, WaypointTrainConfig

__all__ = ["PolicyCommand", "WaypointCommand", "main"]

#: ``--resume`` (True) / ``--no-resume`` (False) / neither (None) for a ``bool | None`` field
TriState = tyro.conf.DisallowNone[bool | None]
#: ``-v`` / ``--verbose`` (no ``--no-verbose``)
Verbose = tyro.conf.FlagCreatePairsOff[Annotated[bool, tyro.conf.arg(aliases=("-v",))]]


@dataclasses.dataclass(frozen=True)
class PolicyCommand(PolicyTrainConfig):
    """Imitation training of the policy (the settings of `train_policy`)."""

    resume: TriState = None  # from out/checkpoint.pt: required (--resume), never, or if present
    verbose: Verbose = False  # info logging


@dataclasses.dataclass(frozen=True)
class WaypointCommand(WaypointTrainConfig):
    """Train the depth waypoint predictor (the settings of `train_waypoints`)."""

    verbose: Verbose = False  # info logging


def _settings(cmd: Any, cls: type) -> Any:
    """The ``cls`` settings of the command ``cmd`` (its fields without the job options)."""
    return cls(**{f.name: getattr(cmd, f.name) for f in dataclasses.fields(cls)})


def _work(cmd: PolicyCommand | WaypointCommand) -> None:
    logging.basicConfig(
        level=logging.INFO if cmd.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if isinstance(cmd, PolicyCommand):
        from vln_policy.train import train_policy

        print(f"wrote {train_policy(_settings(cmd, PolicyTrainConfig))}")
    else:
        from vln_policy.train import train_waypoints

        path, metrics = train_waypoints(_settings(cmd, WaypointTrainConfig))
        print(f"wrote {path}")
        print(json.dumps(metrics, indent=2))


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (module docstring)."""
    return run_command(
        "vln-train",
        {"policy": PolicyCommand, "waypoints": WaypointCommand},
        _work,
        argv,
        description="Train the lookahead policy (imitation) or the waypoint predictor.",
    )


if __name__ == "__main__":
    raise SystemExit(main())
