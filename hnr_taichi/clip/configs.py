"""open_clip model configurations used by the project, and their parameter counts.

The synthetic CLIP is a small open_clip ``CLIP`` that keeps what the rest of the project relies
on from the paper's ViT-B/32: patch 32 at 224 x 224 (a 7 x 7 grid) and a 512-d joint embedding,
with the standard CLIP BPE tokenizer (so instructions tokenize exactly as for a real CLIP), but
narrow and shallow towers so that it trains on the synthetic world on a CPU.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import open_clip
import torch

__all__ = [
    "SYNTHETIC_CLIP_NAME",
    "SYNTHETIC_CLIP_CONFIG",
    "synthetic_clip_config",
    "build_clip_model",
    "clip_parameter_count",
    "estimated_file_size",
]

SYNTHETIC_CLIP_NAME = "hnr-synthetic-clip"

# An open_clip model config (the same layout as open_clip's model_configs/*.json).
SYNTHETIC_CLIP_CONFIG: dict[str, Any] = {
    "embed_dim": 512,  # joint embedding and grid feature size D (as ViT-B/32)
    "quick_gelu": False,
    "vision_cfg": {
        "image_size": 224,  # input size (views are 224 x 224)
        "patch_size": 32,  # 224 / 32 = 7 x 7 grid, as ViT-B/32
        "width": 256,  # ViT-B/32: 768
        "layers": 4,  # ViT-B/32: 12
        "head_width": 64,  # 4 heads
        "mlp_ratio": 4.0,
    },
    "text_cfg": {
        "context_length": 77,  # CLIP's context; instructions are ~25 words
        "vocab_size": 49408,  # the CLIP BPE vocabulary (open_clip.SimpleTokenizer)
        "width": 128,  # ViT-B/32: 512
        "heads": 2,  # head width 64
        "layers": 4,  # ViT-B/32: 12
        "mlp_ratio": 4.0,
    },
}


def synthetic_clip_config() -> dict[str, Any]:
    """A deep copy of :data:`SYNTHETIC_CLIP_CONFIG` (safe to modify)."""
    return copy.deepcopy(SYNTHETIC_CLIP_CONFIG)


def build_clip_model(
    config: dict[str, Any], device: str | torch.device | None = None
) -> open_clip.CLIP | open_clip.CustomTextCLIP:
    """Build an open_clip model with random weights from an open_clip model config dict.

    Args:
        config: ``{"embed_dim", "vision_cfg", "text_cfg", ...}`` as in open_clip's
            ``model_configs/*.json``; ``custom_text: true`` builds a ``CustomTextCLIP``.
        device: where to allocate the parameters (``"meta"`` for no memory at all).
    """
    if not isinstance(config, dict):
        raise TypeError(f"config must be an open_clip model config dict, got {type(config)}")
    missing = {"embed_dim", "vision_cfg", "text_cfg"} - set(config)
    if missing:
        raise ValueError(
            "config must have the keys embed_dim, vision_cfg and text_cfg; "
            f"missing {sorted(missing)}"
        )
    kwargs = copy.deepcopy(config)
    custom_text = bool(kwargs.pop("custom_text", False))
    kwargs.pop("multimodal_cfg", None)
    cls = open_clip.CustomTextCLIP if custom_text else open_clip.CLIP
    with torch.device(device) if device is not None else contextlib.nullcontext():
        return cls(**kwargs)


def clip_parameter_count(config: dict[str, Any] | None = None) -> dict[str, int]:
    """Parameter counts of an open_clip model config (default: the synthetic CLIP).

    Built on the meta device, so it allocates nothing.

    Returns:
        ``{"visual": ..., "text": ..., "other": ..., "total": ...}`` where ``text`` is the
        text tower (token and positional embedding, transformer, final LN, projection) and
        ``other`` the logit scale / bias.
    """
    model = build_clip_model(config if config is not None else SYNTHETIC_CLIP_CONFIG, "meta")
    total = sum(p.numel() for p in model.parameters())
    visual = sum(p.numel() for p in model.visual.parameters())
    other = sum(
        p.numel() for name, p in model.named_parameters() if name in ("logit_scale", "logit_bias")
    )
    return {"visual": visual, "text": total - visual - other, "other": other, "total": total}


def estimated_file_size(config: dict[str, Any] | None = None, half: bool = True) -> int:
    """Approximate checkpoint size in bytes (2 bytes per parameter if ``half``, else 4)."""
    return clip_parameter_count(config)["total"] * (2 if half else 4)
