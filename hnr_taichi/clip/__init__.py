"""CLIP features for HNR: an open_clip grid encoder, image / crop / text embeddings, weights.

- :class:`ClipEncoder` (:class:`ClipEncoderConfig`): ``[n_views, H, W, D]`` grid features
  (patch tokens -> ln_post -> proj), pooled embeddings of views and crops, text embeddings and
  per-token text features.
- :func:`load_clip`: weights from ``"synthetic_v2"`` (:data:`DEFAULT_CLIP_SPEC`, shipped in
  assets/) or its version 1 ``"synthetic"``, an open_clip pretrained tag
  (``"ViT-B-32:openai"``), a local checkpoint, or ``"random"`` (tests).
- :data:`SYNTHETIC_CLIP_CONFIG`: the small open_clip config of the synthetic CLIP (7 x 7 grid,
  D = 512) and :func:`clip_parameter_count`.
"""

from hnr_taichi.clip.configs import (
    SYNTHETIC_CLIP_CONFIG,
    SYNTHETIC_CLIP_NAME,
    build_clip_model,
    clip_parameter_count,
    estimated_file_size,
    synthetic_clip_config,
)
from hnr_taichi.clip.encoder import (
    ClipEncoder,
    ClipEncoderConfig,
    TextTokenFeatures,
    ViewFeatures,
    bf16_supported,
    grid_cell_boxes,
)
from hnr_taichi.clip.weights import (
    CLIP_MODEL_NAME,
    DEFAULT_CLIP_SPEC,
    SYNTHETIC_SPECS,
    ClipWeightsUnavailableError,
    LoadedClip,
    infer_clip_config,
    load_clip,
    random_clip,
    save_clip,
    synthetic_clip_path,
)

__all__ = [
    "CLIP_MODEL_NAME",
    "DEFAULT_CLIP_SPEC",
    "SYNTHETIC_SPECS",
    "SYNTHETIC_CLIP_CONFIG",
    "SYNTHETIC_CLIP_NAME",
    "ClipEncoder",
    "ClipEncoderConfig",
    "ClipWeightsUnavailableError",
    "LoadedClip",
    "TextTokenFeatures",
    "ViewFeatures",
    "bf16_supported",
    "build_clip_model",
    "clip_parameter_count",
    "estimated_file_size",
    "grid_cell_boxes",
    "infer_clip_config",
    "load_clip",
    "random_clip",
    "save_clip",
    "synthetic_clip_config",
    "synthetic_clip_path",
]
