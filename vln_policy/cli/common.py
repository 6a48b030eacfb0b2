"""Shared options of the vln command lines: default asset paths, the model and agent options
of vln-navigate and vln-eval (`ModelOptions`, loaded with `vln_policy.checkpoints.load_setup`:
checkpoints with clear fallbacks, a missing checkpoint named together with the command that
creates it). `load_setup`, `LoadedSetup`, `default_policy_path` and the checkpoint settings
tables are re-exported from `vln_policy.checkpoints`."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import tyro

from hnr_taichi import checks
from vln_policy.agent import VARIANTS
from vln_policy.checkpoints import (
    ASSETS,
    DEFAULT_CLIP,
    DEFAULT_HNR,
    LEGACY_AGENT_SETTINGS,
    RETIRED_AGENT_SETTINGS,
    LoadedSetup,
    _pick_policy,  # noqa: F401 - its old home
    default_policy_path,
    load_setup,
)

__all__ = [
    "ASSETS",
    "DEFAULT_CLIP",
    "DEFAULT_EPISODES",
    "DEFAULT_GROUND_TRUTH",
    "DEFAULT_HOUSES",
    "DEFAULT_HNR",
    "DEFAULT_WAYPOINTS",
    "LEGACY_AGENT_SETTINGS",
    "RETIRED_AGENT_SETTINGS",
    "LoadedSetup",
    "Flag",
    "FolderOrNone",
    "ModelOptions",
    "Variant",
    "WaypointSource",
    "default_policy_path",
    "load_setup",
]

logger = logging.getLogger(__name__)

DEFAULT_EPISODES = ASSETS / "episodes_v2" / "val_unseen.json.gz"
DEFAULT_GROUND_TRUTH = ASSETS / "episodes_v2" / "val_unseen_gt.json.gz"
DEFAULT_HOUSES = ASSETS / "episodes_v2" / "houses"
DEFAULT_WAYPOINTS = ASSETS / "policy" / "waypoints.pt"


Flag = Annotated[bool, tyro.conf.FlagCreatePairsOff]
"""A boolean option given as a bare flag (``--quiet``), with no ``--no-quiet`` twin."""

FolderOrNone = Annotated[Path | None, tyro.conf.arg(metavar="DIR")]
"""An optional folder option, shown as ``--option DIR``."""

Variant = Literal["single_view", "hnr_lookahead", "gt_lookahead"]
"""A candidate representation (`vln_policy.agent.VARIANTS`) as a command-line choice."""

if get_args(Variant) != VARIANTS:  # pragma: no cover - a variant added to the agent only
    raise ImportError(f"Variant {get_args(Variant)} does not list the agent's VARIANTS {VARIANTS}")

WaypointSource = Literal["auto", "predictor", "occupancy"]
"""``--waypoint-source``: the agent's candidate sources, or auto (the predictor when its
checkpoint exists, else the occupancy-grid oracle)."""


@dataclass(frozen=True)
class ModelOptions:
    """The model and agent options shared by vln-navigate and vln-eval (flat flags of the
    commands that inherit it): the checkpoints and how the agent uses them.

    A checkpoint that is not there is replaced by a fallback the run reports (no policy: a
    randomly initialised one; no waypoint predictor: the occupancy-grid oracle; no HNR: a
    randomly initialised HNRConfig.small()), except a ``--policy`` given explicitly.
    """

    policy: Path | None = None  # policy checkpoint (None: assets/policy/policy_<variant>.pt)
    waypoints: Path = DEFAULT_WAYPOINTS  # waypoint predictor (missing: the occupancy-grid oracle)
    hnr: Path | None = None  # HNR checkpoint for hnr_lookahead (None: the policy's, else v4)
    clip: str | None = None  # CLIP weights spec (None: the one the policy was trained with)
    waypoint_source: WaypointSource = "auto"  # candidate source (auto: the predictor if it exists)
    max_decisions: int | None = None  # decisions per episode (None: the policy's, else 15)
    candidate_only: Flag = False  # score candidates only (no path-branch max over lookahead nodes)
    seed: int = 0  # seed of the random fallback weights

    def __post_init__(self) -> None:
        checks.one_of("--waypoint-source", self.waypoint_source, get_args(WaypointSource))
        if self.max_decisions is not None:
            checks.integer("--max-decisions", self.max_decisions, minimum=1, wrong_type=ValueError)
        checks.integer("--seed", self.seed, wrong_type=ValueError)
        if self.clip is not None:
            checks.text(
                "--clip", self.clip, strip=True, what="a CLIP weights spec", wrong_type=ValueError
            )

    def load(self, variant: str, **overrides: Any) -> LoadedSetup:
        """`load_setup` of ``variant`` with these options; ``overrides`` replace some of them
        (e.g. ``policy=``, ``candidate_only=`` of one evaluated configuration)."""
        kw = {f.name: getattr(self, f.name) for f in dataclasses.fields(ModelOptions)}
        kw.update(overrides)
        return load_setup(variant, **kw)
