"""Loading what navigation runs on: the policy checkpoints of `vln_policy.train`, HNR for
navigation, the networks of a run (`NavigationModels`) from their specs and paths, and
everything a navigation run needs with reported fallbacks (`load_setup`: a missing checkpoint
is named together with the command that creates it and replaced by a stand-in).

The default checkpoints are in the assets folder (`ASSETS`): the policies at scale in
``policy/v2/`` (`DEFAULT_POLICIES`, `default_policy_path`: the HNR-lookahead default is the
policy trained on ground-truth lookahead, run on HNR's predictions), the synthetic CLIP version 2
``clip/synthetic_clip_v2.pt`` (`DEFAULT_CLIP`, for a policy that records none)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from hnr_taichi import checks
from hnr_taichi.assets import DEFAULT_HNR_FILE, assets_dir, recorded_asset
from hnr_taichi.checkpoint import load_checkpoint
from vln_policy.agent import VARIANTS, AgentConfig, NavigationModels
from vln_policy.model import POLICY_MODEL_NAME, PolicyConfig, PolicyModel
from vln_policy.waypoints import load_waypoint_predictor

__all__ = [
    "ASSETS",
    "DEFAULT_CLIP",
    "DEFAULT_HNR",
    "DEFAULT_POLICIES",
    "FALLBACK_MAX_DECISIONS",
    "LEGACY_AGENT_SETTINGS",
    "RETIRED_AGENT_SETTINGS",
    "LoadedSetup",
    "auto_variant",
    "check_hnr_clip",
    "build_models",
    "default_policy_path",
    "load_hnr",
    "load_policy_checkpoint",
    "load_setup",
    "recorded_asset",
]

ASSETS = assets_dir()  # $HNR_TAICHI_ASSETS, the checkout or the installed copy
DEFAULT_CLIP = ASSETS / "clip" / "synthetic_clip_v2.pt"
DEFAULT_HNR = ASSETS / DEFAULT_HNR_FILE  # trained on DEFAULT_CLIP's features

FALLBACK_MAX_DECISIONS = 15  # decision budget of a policy that records none (or a random one)

#: the default policy of each variant, inside ``ASSETS / "policy"``: seed 0 of the policies at
#: scale (``scripts/train_policies_v2.sh``); HNR lookahead runs the policy trained on
#: ground-truth lookahead features (HNR's predictions stand in for them, as in the paper)
DEFAULT_POLICIES = {
    "single_view": "v2/policy_single_view_s0.pt",
    "gt_lookahead": "v2/policy_gt_lookahead_s0.pt",
    "hnr_lookahead": "v2/policy_gt_lookahead_s0.pt",
}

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
    "lookahead_depth_resolution": 12,
}


def check_hnr_clip(hnr: str | Path, clip: str) -> None:
    """HNR predicts the features of one CLIP: raise ValueError naming both when the HNR
    checkpoint records a CLIP file (its SHA-256) other than the ``clip`` spec the policy runs.
    Nothing is checked where either side has no file (random weights, an open_clip tag)."""
    from hnr_taichi.pretrain import clip_file_sha256

    extra = load_checkpoint(hnr, expected_model="hnr").extra
    want = extra.get("clip_sha256") if isinstance(extra, dict) else None
    have = clip_file_sha256(clip)
    if want and have and want != have:
        raise ValueError(
            f"--hnr: {str(hnr)!r} predicts the features of the CLIP {extra.get('clip')!r} "
            f"(sha256 {want[:12]}...), but the policy runs the CLIP {clip!r} (sha256 "
            f"{have[:12]}...): pass the HNR trained with that CLIP (--hnr) or its CLIP (--clip)"
        )


def default_policy_path(variant: str) -> Path:
    """The shipped default policy of ``variant`` (`DEFAULT_POLICIES`)."""
    checks.one_of("variant", variant, tuple(DEFAULT_POLICIES))
    return ASSETS / "policy" / DEFAULT_POLICIES[variant]


def build_models(
    clip: str,
    waypoints: str | None = None,
    hnr: str | None = None,
    policy: PolicyModel | None = None,
    device: str = "cpu",
) -> NavigationModels:
    """Load CLIP, the waypoint predictor and HNR from specs / checkpoint paths."""
    from hnr_taichi.clip import ClipEncoder, load_clip

    encoder = ClipEncoder(load_clip(clip, device=device))
    wp = load_waypoint_predictor(waypoints) if waypoints else None
    model = None
    model = load_hnr(hnr, device) if hnr else None
    return NavigationModels(encoder, policy, wp, model)  # type: ignore[arg-type]


def load_hnr(path: str | Path, device: str = "cpu") -> Any:
    """An HNR checkpoint for navigation: eval mode, bf16 autocast where the device has
    bfloat16 matrix instructions (outputs within cosine 0.9999 of fp32, see hnr-bench
    --model), fp32 otherwise."""
    from hnr_taichi.clip import bf16_supported
    from hnr_taichi.model import HNR

    model = HNR.load(path, map_location=device).eval()
    return model.set_precision("bf16" if bf16_supported(device) else "fp32")


def load_policy_checkpoint(path: str | Path) -> tuple[PolicyModel, dict[str, Any]]:
    """Load a policy checkpoint written by `train_policy`: ``(model in eval mode, meta)``;
    ``meta`` has ``agent`` (AgentConfig fields), ``clip``, ``waypoints``, ``hnr``,
    ``iteration``. Raises ValueError (naming the file) for another model's checkpoint."""
    ckpt = load_checkpoint(path, expected_model=POLICY_MODEL_NAME)
    try:
        model = PolicyModel(PolicyConfig(**ckpt.config))
        model.load_state_dict(ckpt.state["model"])
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:
        raise ValueError(f"checkpoint file {str(path)!r}: not a loadable policy ({exc})") from exc
    meta = {k: v for k, v in ckpt.state.items() if k not in ("model", "optimizer")}
    return model.eval(), meta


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
    max_decisions: int | None = None,
    candidate_only: bool = False,
    seed: int = 0,
    **agent_overrides: Any,
) -> LoadedSetup:
    """Load everything a navigation run needs, with fallbacks that are written to ``notes``.

    Raises:
        ValueError: a checkpoint of another model (the message names the file and the model).
    """
    from hnr_taichi.clip import ClipEncoder, load_clip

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
        if (variant, trained_variant) == ("hnr_lookahead", "gt_lookahead"):
            notes.append(
                "policy: trained on ground-truth lookahead features, run on HNR's predictions"
            )
        elif trained_variant and trained_variant != variant:
            notes.append(
                f"note: the policy was trained for {trained_variant!r}, run here as {variant!r}"
            )
    else:
        notes.append(
            f"policy: MISSING {default_policy_path(variant)} -> using a RANDOMLY INITIALISED "
            f"policy (seed {seed}); create it with: vln-train policy --variant {variant} "
            f"--out runs/policy_{variant} and copy runs/policy_{variant}/policy.pt there"
        )
    clip_spec = clip or recorded_asset(meta.get("clip"))
    if clip_spec is None:
        clip_spec = str(DEFAULT_CLIP) if DEFAULT_CLIP.is_file() else "random"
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

        if hnr is None:  # the HNR the policy was trained with, else the shipped default
            hnr = recorded_asset(meta.get("hnr")) or str(DEFAULT_HNR)
        if Path(hnr).is_file():
            check_hnr_clip(hnr, clip_spec)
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
        max_decisions=max_decisions or agent_kw.get("max_decisions") or FALLBACK_MAX_DECISIONS,
        branch_max=not candidate_only,
    )
    agent_kw.update(agent_overrides)
    config = AgentConfig(**agent_kw)
    models = NavigationModels(encoder, model, wp, hnr_model)
    return LoadedSetup(models, config, notes, path, clip_spec)


def auto_variant(policy: Path | None) -> str:
    """The variant the given policy was trained for; without one, the method's own variant
    (HNR lookahead) when its default policy is shipped, else single-view."""
    path = policy
    if path is None:
        return "hnr_lookahead" if default_policy_path("hnr_lookahead").is_file() else "single_view"
    if Path(path).is_file():
        _, meta = load_policy_checkpoint(path)
        return meta.get("agent", {}).get("variant", "single_view")
    return "single_view"
