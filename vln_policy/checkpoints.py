"""Loading what navigation runs on: the policy checkpoints of `vln_policy.train`, HNR for
navigation, and the networks of a run (`NavigationModels`) from their specs and paths."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hnr_taichi.checkpoint import load_checkpoint
from vln_policy.agent import NavigationModels
from vln_policy.model import POLICY_MODEL_NAME, PolicyConfig, PolicyModel
from vln_policy.waypoints import load_waypoint_predictor

__all__ = ["build_models", "load_hnr", "load_policy_checkpoint"]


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
