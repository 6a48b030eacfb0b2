"""Shared loading for the vln command lines: default asset paths, the model and agent options
of vln-navigate and vln-eval (`ModelOptions`), checkpoints with clear fallbacks (a missing
checkpoint is named together with the command that creates it)."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

import torch
import tyro

from hnr_taichi import checks
from hnr_taichi.assets import assets_dir
from vln_policy.agent import VARIANTS, AgentConfig, NavigationModels

__all__ = [
    "ASSETS",
    "DEFAULT_EPISODES",
    "DEFAULT_GROUND_TRUTH",
    "DEFAULT_HOUSES",
    "DEFAULT_HNR",
    "DEFAULT_WAYPOINTS",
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

ASSETS = assets_dir()  # $HNR_TAICHI_ASSETS, the checkout or the installed copy
DEFAULT_EPISODES = ASSETS / "episodes" / "val_unseen.json.gz"
DEFAULT_GROUND_TRUTH = ASSETS / "episodes" / "val_unseen_gt.json.gz"
DEFAULT_HOUSES = ASSETS / "episodes" / "houses"
DEFAULT_WAYPOINTS = ASSETS / "policy" / "waypoints.pt"
DEFAULT_HNR = ASSETS / "hnr" / "hnr_small.pt"
DEFAULT_CLIP = ASSETS / "clip" / "synthetic_clip.pt"

#: agent settings that earlier policy checkpoints record and the agent no longer has, with why
RETIRED_AGENT_SETTINGS = {
    "lookahead_depth_size": "HNR's lookahead depth now comes from its RGB-D branch, see "
    "AgentConfig.lookahead_depth_resolution and waypoint_depth_size",
}


#: agent settings added later, with the value that reproduces a checkpoint that predates them
#: (the behaviour it was trained and evaluated with)
LEGACY_AGENT_SETTINGS = {
    "stop_against": "branch",
    "lookahead_max_turn_deg": 180.0,
    "lookahead_beyond_candidate": False,
    "teacher_stop_when_no_closer": False,
    "candidate_keeps_current_view": False,
}


def default_policy_path(variant: str) -> Path:
    """``assets/policy/policy_<variant>.pt``."""
    return ASSETS / "policy" / f"policy_{variant}.pt"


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
    hnr: Path = DEFAULT_HNR  # HNR checkpoint (hnr_lookahead)
    clip: str | None = None  # CLIP weights spec (None: the one the policy was trained with)
    waypoint_source: WaypointSource = "auto"  # candidate source (auto: the predictor if it exists)
    max_decisions: int = 15  # policy decisions per episode
    candidate_only: Flag = False  # score candidates only (no path-branch max over lookahead nodes)
    seed: int = 0  # seed of the random fallback weights

    def __post_init__(self) -> None:
        checks.one_of("--waypoint-source", self.waypoint_source, get_args(WaypointSource))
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


@dataclass
class LoadedSetup:
    """Models + agent config + human-readable notes on what was loaded or substituted."""

    models: NavigationModels
    config: AgentConfig
    notes: list[str]
    policy_path: Path | None
    clip_spec: str


def _pick_policy(variant: str, given: Path | None) -> Path | None:
    if given is not None:
        if not given.is_file():
            raise FileNotFoundError(
                f"--policy: expected an existing policy checkpoint, got {str(given)!r}"
            )
        return given
    for v in (variant, "single_view"):
        p = default_policy_path(v)
        if p.is_file():
            return p
    return None


def load_setup(
    variant: str,
    policy: Path | None,
    waypoints: Path | None,
    hnr: Path | None,
    clip: str | None,
    waypoint_source: str = "auto",
    max_decisions: int = 15,
    candidate_only: bool = False,
    seed: int = 0,
    **agent_overrides: Any,
) -> LoadedSetup:
    """Load everything a navigation run needs, with fallbacks that are written to ``notes``.

    Raises:
        ValueError: a checkpoint of another model (the message names the file and the model).
    """
    from hnr_taichi.clip import ClipEncoder, load_clip
    from vln_policy.checkpoints import load_policy_checkpoint
    from vln_policy.model import PolicyConfig, PolicyModel
    from vln_policy.waypoints import load_waypoint_predictor

    checks.one_of("--variant", variant, VARIANTS)
    notes: list[str] = []
    path = _pick_policy(variant, policy)
    meta: dict[str, Any] = {}
    model = None
    if path is not None:
        model, meta = load_policy_checkpoint(path)
        trained_variant = meta.get("agent", {}).get("variant")
        notes.append(
            f"policy: {path} (trained as {trained_variant}, {meta.get('iteration')} iterations)"
        )
        if trained_variant and trained_variant != variant:
            notes.append(
                f"note: the policy was trained for {trained_variant!r}, run here as {variant!r}"
            )
    else:
        notes.append(
            f"policy: MISSING {default_policy_path(variant)} -> using a RANDOMLY INITIALISED "
            f"policy (seed {seed}); create it with: vln-train policy --variant {variant} "
            f"--out runs/policy_{variant} and copy runs/policy_{variant}/policy.pt there"
        )
    clip_spec = clip or meta.get("clip")
    if clip_spec is None:
        clip_spec = "synthetic" if DEFAULT_CLIP.is_file() else "random"
        if clip_spec == "random":
            notes.append(
                f"clip: MISSING {DEFAULT_CLIP} -> random CLIP weights (train the synthetic "
                "CLIP with scripts/train_synthetic_clip.py)"
            )
    encoder = ClipEncoder(load_clip(clip_spec, seed=0))
    notes.append(f"clip: {clip_spec} ({encoder.source})")
    if model is None:
        torch.manual_seed(seed)
        model = PolicyModel(
            PolicyConfig(
                hidden_size=128,
                n_heads=4,
                ffn_size=256,
                text_dim=int(encoder.text_width),
                view_dim=int(encoder.embed_dim),
            )
        ).eval()
    wp = None
    if waypoint_source in ("auto", "predictor"):
        if waypoints is not None and Path(waypoints).is_file():
            wp = load_waypoint_predictor(waypoints)
            notes.append(f"waypoints: {waypoints}")
            source = "predictor"
        elif waypoint_source == "predictor":
            raise FileNotFoundError(
                f"--waypoints: expected an existing waypoint checkpoint, got {str(waypoints)!r} "
                "(create it with: vln-train waypoints --out runs/waypoints)"
            )
        else:
            source = "occupancy"
            notes.append(
                f"waypoints: MISSING {waypoints} -> occupancy-grid oracle candidates; create it "
                "with: vln-train waypoints --out runs/waypoints (then copy waypoints.pt)"
            )
    else:
        source = "occupancy"
        notes.append("waypoints: occupancy-grid oracle (--waypoint-source occupancy)")
    hnr_model = None
    if variant == "hnr_lookahead":
        from hnr_taichi.model import HNR, HNRConfig
        from vln_policy.checkpoints import load_hnr

        if hnr is not None and Path(hnr).is_file():
            hnr_model = load_hnr(hnr)
            notes.append(f"hnr: {hnr} ({hnr_model.precision})")
        else:
            torch.manual_seed(seed)
            hnr_model = HNR(HNRConfig.small()).eval()
            notes.append(
                f"hnr: MISSING {hnr} -> a RANDOMLY INITIALISED HNRConfig.small() model; "
                "create it with the HNR pre-training command (hnr-pretrain)"
            )
    agent_kw = dict(meta.get("agent", {}))
    if "agent" in meta:
        for key, value in LEGACY_AGENT_SETTINGS.items():
            agent_kw.setdefault(key, value)
    known = {f.name for f in dataclasses.fields(AgentConfig)}
    for key in sorted(set(agent_kw) - known):
        if key not in RETIRED_AGENT_SETTINGS:
            raise ValueError(
                f"checkpoint file {str(path)!r}: unknown agent setting {key!r} "
                f"(expected AgentConfig fields: {sorted(known)})"
            )
        notes.append(f"agent: ignoring {key}={agent_kw.pop(key)!r} ({RETIRED_AGENT_SETTINGS[key]})")
    agent_kw.update(
        variant=variant,
        waypoint_source=source,
        max_decisions=max_decisions,
        branch_max=not candidate_only,
    )
    agent_kw.update(agent_overrides)
    config = AgentConfig(**agent_kw)
    models = NavigationModels(encoder, model, wp, hnr_model)
    return LoadedSetup(models, config, notes, path, clip_spec)
