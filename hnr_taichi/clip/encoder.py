"""CLIP grid features, image and text embeddings over any open_clip ViT.

The grid encoder follows HNR (PAPER.md, "Feature cloud"): the patch tokens of the last
transformer block go through the final LayerNorm (``ln_post``) and the visual projection
(``proj``) and are reshaped to the patch grid, ``[n_views, H, W, D]``: 7 x 7 x 512 for ViT-B/32
at 224 x 224. ``grid[i, h, w]`` belongs to the patch in pixel rows ``h * p .. (h + 1) * p`` and
columns ``w * p .. (w + 1) * p`` of the (resized) view, ``p`` the patch size.

Preprocessing is done in torch on the whole batch: uint8 (0..255) or float (0..1) RGB
``[n_views, H, W, 3]`` is resized to the model's input size (bicubic with antialiasing, squashed
if not square: no centre crop, so the grid keeps covering the whole view) and normalised with
the model's mean and std.

Example::

    enc = ClipEncoder.from_config(ClipEncoderConfig(spec="synthetic"))
    views = enc.encode_views(rgb)            # rgb: uint8 [12, 224, 224, 3]
    views.grid.shape, views.embedding.shape  # [12, 7, 7, 512], [12, 512]
    text = enc.text_embeddings(["a blue sofa in the living room"])  # [1, 512]
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hnr_taichi import checks
from hnr_taichi.clip.weights import LoadedClip, load_clip

__all__ = [
    "ClipEncoderConfig",
    "ClipEncoder",
    "ViewFeatures",
    "TextTokenFeatures",
    "bf16_supported",
    "grid_cell_boxes",
]

logger = logging.getLogger(__name__)

_PRECISIONS = ("fp32", "bf16")
_INTERPOLATIONS = {"bicubic": "bicubic", "bilinear": "bilinear", "nearest": "nearest-exact"}


@dataclass(frozen=True)
class ClipEncoderConfig:
    """Configuration of a :class:`ClipEncoder`."""

    spec: str = "synthetic_v2"  # weights: "synthetic_v2", "random", "ARCH:TAG", or a file
    device: str = "cpu"  # torch device of the model
    precision: str = "fp32"  # "fp32" (reference) or "bf16" (torch.autocast)
    batch_size: int = 64  # images per forward pass
    seed: int = 0  # seed of random weights (spec "random" only)
    debug: bool = False  # check input value ranges also where that costs a device sync

    def __post_init__(self) -> None:
        if not isinstance(self.spec, str) or not self.spec:
            raise ValueError(f"spec must be a non-empty str, got {self.spec!r}")
        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as error:
            raise ValueError(
                f"device must be a torch device string, got {self.device!r}"
            ) from error
        checks.one_of("precision", self.precision, _PRECISIONS)
        batch_size = checks.integer("batch_size", self.batch_size, minimum=1, wrong_type=ValueError)
        object.__setattr__(self, "batch_size", batch_size)
        object.__setattr__(self, "seed", checks.integer("seed", self.seed, wrong_type=ValueError))


class ViewFeatures(NamedTuple):
    """Features of whole views from one forward pass.

    Attributes:
        grid: ``[n_views, H, W, D]`` patch tokens after ``ln_post`` and ``proj``.
        embedding: ``[n_views, D]`` the pooled image embedding (``model.encode_image``).
    """

    grid: torch.Tensor
    embedding: torch.Tensor


class TextTokenFeatures(NamedTuple):
    """Per-token text features.

    Attributes:
        features: ``[n_texts, n_tokens, D_text]`` after the text tower's final LayerNorm
            (``[n_texts, n_tokens, D]`` when projected). ``n_tokens`` is the longest text of
            the batch (start and end tokens included), not the context length.
        mask: ``[n_texts, n_tokens]`` bool, True for real tokens (start .. end of text).
        tokens: ``[n_texts, n_tokens]`` int64 token ids.
    """

    features: torch.Tensor
    mask: torch.Tensor
    tokens: torch.Tensor


@functools.lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def bf16_supported(device: str | torch.device = "cpu") -> bool:
    """Whether ``device`` has bfloat16 matrix instructions (CPU: AMX-BF16 or AVX512-BF16)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu":
        return False
    if _cpu_flags() & {"amx_bf16", "avx512_bf16"}:
        return True
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def grid_cell_boxes(
    image_height: int, image_width: int, grid_height: int, grid_width: int
) -> torch.Tensor:
    """Pixel boxes of the cells of a ``grid_height x grid_width`` grid over an image.

    Returns:
        ``[grid_height * grid_width, 4]`` float32 ``(x0, y0, x1, y1)``, row-major (the order of
        ``grid.reshape(-1, D)``), for :meth:`ClipEncoder.crop_embeddings`.
    """
    for name, value in (
        ("image_height", image_height),
        ("image_width", image_width),
        ("grid_height", grid_height),
        ("grid_width", grid_width),
    ):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    ys = torch.linspace(0, image_height, grid_height + 1)
    xs = torch.linspace(0, image_width, grid_width + 1)
    y0, x0 = torch.meshgrid(ys[:-1], xs[:-1], indexing="ij")
    y1, x1 = torch.meshgrid(ys[1:], xs[1:], indexing="ij")
    return torch.stack([x0, y0, x1, y1], dim=-1).reshape(-1, 4)


class ClipEncoder(nn.Module):
    """Grid features, image and text embeddings of an open_clip model (frozen, eval mode).

    Not differentiable: every method runs under ``torch.no_grad``. Outputs are float32 on the
    model's device, whatever the precision.
    """

    def __init__(
        self,
        clip: LoadedClip,
        *,
        precision: str = "fp32",
        batch_size: int = 64,
        debug: bool = False,
    ) -> None:
        super().__init__()
        if not isinstance(clip, LoadedClip):
            raise TypeError(f"clip must be a LoadedClip (from load_clip), got {type(clip)}")
        checks.one_of("precision", precision, _PRECISIONS)
        batch_size = checks.integer("batch_size", batch_size, minimum=1, wrong_type=ValueError)
        self.model = clip.model.eval()
        for param in self.model.parameters():
            param.requires_grad_(False)
        self.tokenizer = clip.tokenizer
        self.spec = clip.spec
        self.source = clip.source
        self.open_clip_config = clip.config
        self.precision = precision
        self.batch_size = batch_size
        self.debug = debug
        interpolation = clip.preprocess.get("interpolation", "bicubic")
        self._interpolation = _INTERPOLATIONS.get(interpolation, "bicubic")
        for name in ("mean", "std"):  # not persistent: the state_dict is the CLIP model's
            value = torch.tensor(clip.preprocess[name], dtype=torch.float32, device=self.device)
            self.register_buffer(name, value.view(1, 3, 1, 1), persistent=False)
        if precision == "bf16" and not bf16_supported(self.device):
            logger.warning(
                "precision='bf16' on %s without bfloat16 matrix instructions: expect it to be slow",
                self.device,
            )

    def train(self, mode: bool = True) -> ClipEncoder:
        """The CLIP model stays in eval mode (the encoder is frozen)."""
        super().train(mode)
        self.model.eval()
        return self

    @classmethod
    def from_config(cls, config: ClipEncoderConfig) -> ClipEncoder:
        """Load the weights named by ``config.spec`` and wrap them."""
        if not isinstance(config, ClipEncoderConfig):
            raise TypeError(f"config must be a ClipEncoderConfig, got {type(config)}")
        clip = load_clip(config.spec, device=config.device, seed=config.seed)
        return cls(
            clip, precision=config.precision, batch_size=config.batch_size, debug=config.debug
        )

    # ------------------------------------------------------------------ properties

    @property
    def visual(self) -> nn.Module:
        return self.model.visual

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @property
    def image_size(self) -> tuple[int, int]:
        """The model's input size ``(height, width)``."""
        size = getattr(self.visual, "image_size", 224)
        return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))

    @property
    def supports_grid(self) -> bool:
        """Whether the visual tower is an open_clip ViT whose patch tokens give a grid."""
        visual = self.visual
        return (
            hasattr(visual, "conv1")
            and hasattr(visual, "ln_post")
            and getattr(visual, "proj", None) is not None
            and getattr(visual, "attn_pool", None) is None
        )

    @property
    def patch_size(self) -> tuple[int, int]:
        self._require_grid()
        kernel = self.visual.conv1.kernel_size
        return (int(kernel[0]), int(kernel[1]))

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(H, W)`` of the grid: the input size divided by the patch size."""
        (ih, iw), (ph, pw) = self.image_size, self.patch_size
        return (ih // ph, iw // pw)

    @property
    def embed_dim(self) -> int:
        """D, the size of grid features and image / text embeddings."""
        proj = getattr(self.visual, "proj", None)
        if isinstance(proj, torch.Tensor):
            return int(proj.shape[1])
        return int(self.visual.output_dim)

    @property
    def text_width(self) -> int:
        """D_text, the size of per-token text features (before the text projection)."""
        return int(self._text_parts()["token_embedding"].weight.shape[1])

    @property
    def context_length(self) -> int:
        return int(self._text_parts()["positional_embedding"].shape[0])

    def _require_grid(self) -> None:
        if not self.supports_grid:
            raise TypeError(
                "grid features need an open_clip VisionTransformer without attentional pooling; "
                f"this model's visual tower is {type(self.visual).__name__}"
            )

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ images

    def _check_images(self, images: torch.Tensor | np.ndarray) -> torch.Tensor:
        if isinstance(images, np.ndarray):
            images = torch.from_numpy(images)
        if not isinstance(images, torch.Tensor):
            raise TypeError(
                f"images must be a torch.Tensor [n_views, H, W, 3], got {type(images).__name__}"
            )
        if images.dtype != torch.uint8 and not images.is_floating_point():
            raise TypeError(
                f"images must be uint8 (0..255) or floating point (0..1), got dtype {images.dtype}"
            )
        if images.ndim != 4 or images.shape[-1] != 3:
            hint = " (a single view? use images[None])" if images.ndim == 3 else ""
            raise ValueError(
                f"images must have shape [n_views, H, W, 3] (RGB, channels last), got "
                f"{tuple(images.shape)}{hint}"
            )
        if images.shape[1] < 1 or images.shape[2] < 1:
            raise ValueError(f"images must have H, W >= 1, got shape {tuple(images.shape)}")
        if images.is_floating_point() and images.numel() and (images.is_cpu or self.debug):
            low, high = float(images.min()), float(images.max())
            if not (math.isfinite(low) and math.isfinite(high)) or low < -1e-3 or high > 1 + 1e-3:
                raise ValueError(
                    f"float images must be RGB in [0, 1], got values in [{low}, {high}] "
                    f"(pass uint8 for 0..255)"
                )
        return images

    def _to_unit_nchw(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 / float ``[n, H, W, 3]`` -> float32 ``[n, 3, H, W]`` in [0, 1] on the device."""
        x = images.to(self.device, non_blocking=True).permute(0, 3, 1, 2)
        if x.dtype == torch.uint8:
            return x.float().div_(255.0)
        return x.float()

    def _resize_normalize(self, x: torch.Tensor) -> torch.Tensor:
        """float ``[n, 3, h, w]`` in [0, 1] -> normalised ``[n, 3, S, S]`` at the input size."""
        size = self.image_size
        if tuple(x.shape[-2:]) != size:
            antialias = self._interpolation in ("bicubic", "bilinear")
            x = F.interpolate(
                x,
                size=size,
                mode=self._interpolation,
                antialias=antialias,
                **({"align_corners": False} if antialias else {}),
            ).clamp_(0.0, 1.0)
        return (x - self.mean) / self.std

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 / float RGB ``[n_views, H, W, 3]`` -> model input ``[n_views, 3, S, S]``."""
        images = self._check_images(images)
        return self._resize_normalize(self._to_unit_nchw(images))

    def _vision_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Model input ``[b, 3, S, S]`` -> tokens after the last block ``[b, 1 + H*W, width]``."""
        visual = self.visual
        if hasattr(visual, "_embeds"):
            h = visual._embeds(x)
        else:  # older open_clip: the same steps spelled out
            h = visual.conv1(x)
            h = h.reshape(h.shape[0], h.shape[1], -1).permute(0, 2, 1)
            cls = visual.class_embedding.to(h.dtype).expand(h.shape[0], 1, -1)
            h = torch.cat([cls, h], dim=1) + visual.positional_embedding.to(h.dtype)
            h = visual.patch_dropout(h)
            h = visual.ln_pre(h)
        return _run_transformer(visual.transformer, h)

    def _pooled(self, h: torch.Tensor) -> torch.Tensor:
        """Tokens after the last block -> the image embedding, as ``visual.forward`` does."""
        visual = self.visual
        if hasattr(visual, "_pool"):
            pooled, _ = visual._pool(h)
        else:  # older open_clip
            pool_type = getattr(visual, "pool_type", "tok")
            if getattr(visual, "final_ln_after_pool", False):
                pooled = visual.ln_post(h[:, 1:].mean(1) if pool_type == "avg" else h[:, 0])
            else:
                h = visual.ln_post(h)
                pooled = h[:, 1:].mean(1) if pool_type == "avg" else h[:, 0]
        return pooled @ visual.proj

    def _grid(self, h: torch.Tensor) -> torch.Tensor:
        """Tokens after the last block -> ``[b, H, W, D]`` (patch tokens -> ln_post -> proj)."""
        gh, gw = self.grid_size
        tokens = h[:, 1:]
        if tokens.shape[1] != gh * gw:
            raise RuntimeError(
                f"the vision tower gave {tokens.shape[1]} patch tokens, expected {gh} x {gw}"
            )
        grid = self.visual.ln_post(tokens) @ self.visual.proj
        return grid.reshape(h.shape[0], gh, gw, -1)

    @torch.no_grad()
    def encode_views(self, images: torch.Tensor, normalize: bool = False) -> ViewFeatures:
        """Grid features and pooled embeddings of whole views, from one forward pass.

        Args:
            images: uint8 (0..255) or float (0..1) RGB ``[n_views, H, W, 3]``.
            normalize: L2-normalise the embeddings and every grid feature.

        Returns:
            ``ViewFeatures(grid [n_views, H, W, D], embedding [n_views, D])``, float32.
        """
        self._require_grid()
        images = self._check_images(images)
        gh, gw = self.grid_size
        grids, pooled = [], []
        for start in range(0, images.shape[0], self.batch_size):
            x = self._resize_normalize(self._to_unit_nchw(images[start : start + self.batch_size]))
            with self._autocast():
                h = self._vision_tokens(x)
                grids.append(self._grid(h).float())
                pooled.append(self._pooled(h).float())
        if not grids:
            empty = torch.empty(0, self.embed_dim, device=self.device)
            return ViewFeatures(empty.reshape(0, gh, gw, self.embed_dim), empty)
        grid, embedding = torch.cat(grids), torch.cat(pooled)
        if normalize:
            grid, embedding = F.normalize(grid, dim=-1), F.normalize(embedding, dim=-1)
        return ViewFeatures(grid, embedding)

    def grid_features(self, images: torch.Tensor, normalize: bool = False) -> torch.Tensor:
        """``[n_views, H, W, D]`` grid features of uint8 / float RGB ``[n_views, H, W, 3]``."""
        return self.encode_views(images, normalize=normalize).grid

    @torch.no_grad()
    def _embed_inputs(self, x: torch.Tensor, normalize: bool) -> torch.Tensor:
        out = []
        for start in range(0, x.shape[0], self.batch_size):
            with self._autocast():
                out.append(self.model.encode_image(x[start : start + self.batch_size]).float())
        if not out:
            return torch.empty(0, self.embed_dim, device=self.device)
        emb = torch.cat(out)
        return F.normalize(emb, dim=-1) if normalize else emb

    @torch.no_grad()
    def image_embeddings(self, images: torch.Tensor, normalize: bool = False) -> torch.Tensor:
        """Pooled embeddings ``[n_views, D]`` of whole views ``[n_views, H, W, 3]``.

        Equal to ``model.encode_image`` of the preprocessed views (works for any open_clip
        visual tower, ViT or not).
        """
        images = self._check_images(images)
        chunks = [
            self._resize_normalize(self._to_unit_nchw(images[s : s + self.batch_size]))
            for s in range(0, images.shape[0], self.batch_size)
        ]
        if not chunks:
            return torch.empty(0, self.embed_dim, device=self.device)
        return self._embed_inputs(torch.cat(chunks), normalize)

    @torch.no_grad()
    def crop_embeddings(
        self,
        images: torch.Tensor,
        boxes: torch.Tensor,
        view_index: torch.Tensor | None = None,
        normalize: bool = False,
    ) -> torch.Tensor:
        """Pooled embeddings of crops of views, each resized to the model's input size.

        Args:
            images: uint8 / float RGB ``[n_views, H, W, 3]``.
            boxes: ``[n_boxes, 4]`` ``(x0, y0, x1, y1)`` in pixels of the views (x right,
                y down, ``x1`` / ``y1`` exclusive); fractional boxes are rounded outward to
                whole pixels (floor ``x0, y0``, ceil ``x1, y1``). Must lie inside the view.
            view_index: ``[n_boxes]`` int, which view each box is cut from; may be omitted when
                ``n_views == 1``.
            normalize: L2-normalise the embeddings.

        Returns:
            ``[n_boxes, D]`` float32, equal to :meth:`image_embeddings` of the cut-out crops.
        """
        images = self._check_images(images)
        n_views, height, width = images.shape[:3]
        if not isinstance(boxes, torch.Tensor):
            raise TypeError(f"boxes must be a torch.Tensor [n_boxes, 4], got {type(boxes)}")
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"boxes must have shape [n_boxes, 4], got {tuple(boxes.shape)}")
        n_boxes = boxes.shape[0]
        if view_index is None:
            if n_views != 1 and n_boxes:
                raise ValueError(
                    f"view_index [n_boxes] is required when images has n_views > 1 "
                    f"(got n_views={n_views})"
                )
            view_index = torch.zeros(n_boxes, dtype=torch.long)
        if not isinstance(view_index, torch.Tensor) or view_index.is_floating_point():
            raise TypeError(f"view_index must be an integer torch.Tensor, got {view_index!r}")
        if view_index.shape != (n_boxes,):
            raise ValueError(
                f"view_index must have shape [n_boxes] = [{n_boxes}], got {tuple(view_index.shape)}"
            )
        if n_boxes == 0:
            return torch.empty(0, self.embed_dim, device=self.device)
        box = boxes.detach().to("cpu", torch.float64)
        if not torch.isfinite(box).all():
            raise ValueError("boxes must be finite")
        x0, y0 = box[:, 0].floor().long(), box[:, 1].floor().long()
        x1, y1 = box[:, 2].ceil().long(), box[:, 3].ceil().long()
        views = view_index.detach().to("cpu", torch.long)
        bad = (x0 < 0) | (y0 < 0) | (x1 > width) | (y1 > height) | (x1 <= x0) | (y1 <= y0)
        if bad.any():
            i = int(bad.nonzero()[0])
            raise ValueError(
                f"boxes must be non-empty and inside the {width} x {height} views; box {i} is "
                f"{boxes[i].tolist()}"
            )
        if (views < 0).any() or (views >= n_views).any():
            raise ValueError(
                f"view_index values must be in [0, {n_views}), got "
                f"[{int(views.min())}, {int(views.max())}]"
            )
        crops = []
        for v, a, b, c, d in zip(
            views.tolist(), x0.tolist(), y0.tolist(), x1.tolist(), y1.tolist(), strict=True
        ):
            crop = self._to_unit_nchw(images[v : v + 1, b:d, a:c])
            crops.append(self._resize_normalize(crop))
        return self._embed_inputs(torch.cat(crops), normalize)

    # ------------------------------------------------------------------ text

    def _text_parts(self) -> dict:
        model = self.model
        owner = model if hasattr(model, "token_embedding") else getattr(model, "text", None)
        if owner is None or not hasattr(owner, "token_embedding"):
            raise TypeError(
                "per-token text features need an open_clip CLIP-style text transformer; this "
                f"model's text tower is {type(getattr(model, 'text', model)).__name__}"
            )
        return {
            "token_embedding": owner.token_embedding,
            "positional_embedding": owner.positional_embedding,
            "transformer": owner.transformer,
            "ln_final": owner.ln_final,
            "text_projection": owner.text_projection,
            "attn_mask": getattr(owner, "attn_mask", None),
            "cls_emb": getattr(owner, "cls_emb", None),
            "pool_type": getattr(owner, "text_pool_type", getattr(owner, "pool_type", "argmax")),
            "pad_id": getattr(owner, "pad_id", 0),
        }

    def tokenize(self, texts: Sequence[str]) -> torch.Tensor:
        """Token ids ``[n_texts, context_length]`` (int64, on the model's device)."""
        texts = _check_texts(texts)
        if not texts:
            return torch.empty(0, self.context_length, dtype=torch.long, device=self.device)
        return self.tokenizer(texts).to(self.device)

    @torch.no_grad()
    def text_embeddings(self, texts: Sequence[str], normalize: bool = False) -> torch.Tensor:
        """``[n_texts, D]`` text embeddings (``model.encode_text``); texts beyond the context
        length are truncated by the tokenizer."""
        tokens = self.tokenize(texts)
        out = []
        for start in range(0, tokens.shape[0], self.batch_size):
            with self._autocast():
                out.append(self.model.encode_text(tokens[start : start + self.batch_size]).float())
        if not out:
            return torch.empty(0, self.embed_dim, device=self.device)
        emb = torch.cat(out)
        return F.normalize(emb, dim=-1) if normalize else emb

    @torch.no_grad()
    def text_token_features(self, texts: Sequence[str], project: bool = False) -> TextTokenFeatures:
        """Per-token features of texts, for a policy's instruction encoder.

        Args:
            texts: ``n_texts`` strings.
            project: apply the text projection (features of size D instead of D_text).

        Returns:
            ``TextTokenFeatures(features [n_texts, n_tokens, D_text], mask, tokens)``. With a
            causal text tower (CLIP's) the sequence is cut after the longest text, which leaves
            every real token's feature unchanged; the end-of-text token's projected feature is
            the text embedding.
        """
        parts = self._text_parts()
        tokens = self.tokenize(texts)
        n_texts, ctx = tokens.shape
        positions = torch.arange(ctx, device=tokens.device)
        if parts["pool_type"] == "argmax":
            mask = positions[None, :] <= tokens.argmax(dim=-1, keepdim=True)
        else:
            mask = tokens != parts["pad_id"]
        if n_texts == 0:
            width = self.embed_dim if project else self.text_width
            return TextTokenFeatures(
                torch.empty(0, 0, width, device=self.device), mask[:, :0], tokens[:, :0]
            )
        causal = parts["attn_mask"] is not None and parts["cls_emb"] is None
        length = int(mask.sum(dim=1).max()) if causal else ctx
        tokens, mask = tokens[:, :length], mask[:, :length]
        attn_mask = parts["attn_mask"][:length, :length] if parts["attn_mask"] is not None else None
        transformer = parts["transformer"]
        cast_dtype = (
            transformer.get_cast_dtype() if hasattr(transformer, "get_cast_dtype") else None
        )
        out = []
        for start in range(0, n_texts, self.batch_size):
            chunk = tokens[start : start + self.batch_size]
            with self._autocast():
                x = parts["token_embedding"](chunk)
                if cast_dtype is not None:
                    x = x.to(cast_dtype)
                x = x + parts["positional_embedding"][:length].to(x.dtype)
                x = _run_transformer(transformer, x, attn_mask=attn_mask)
                x = parts["ln_final"](x)
                if project:
                    proj = parts["text_projection"]
                    if isinstance(proj, nn.Linear):
                        x = proj(x)
                    elif proj is not None:
                        x = x @ proj
                out.append(x.float())
        return TextTokenFeatures(torch.cat(out), mask, tokens)

    # ------------------------------------------------------------------ checks

    def extra_repr(self) -> str:
        return (
            f"spec={self.spec!r}, source={self.source!r}, precision={self.precision!r}, "
            f"batch_size={self.batch_size}"
        )


def _check_texts(texts: Sequence[str]) -> list[str]:
    if isinstance(texts, str):
        raise TypeError(f"texts must be a sequence of str, got a single str {texts!r}: use [text]")
    if not isinstance(texts, Sequence) or not all(isinstance(t, str) for t in texts):
        raise TypeError(f"texts must be a sequence of str, got {type(texts).__name__}: {texts!r}")
    return list(texts)


def _run_transformer(
    transformer: nn.Module, x: torch.Tensor, attn_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Run an open_clip ``Transformer`` on batch-first ``[b, L, width]`` tokens.

    open_clip versions with a ``batch_first`` attribute take batch-first input (and transpose
    inside when needed); older ones take ``[L, b, width]``.
    """
    kwargs = {"attn_mask": attn_mask} if attn_mask is not None else {}
    if hasattr(transformer, "batch_first"):
        return transformer(x, **kwargs)
    return transformer(x.permute(1, 0, 2), **kwargs).permute(1, 0, 2)
