"""The synthetic CLIP's training forward passes and loss.

Two exact shortcuts keep training fast on a CPU: :func:`encode_image_fast` runs the stride-32
patch embedding as one matrix product instead of a convolution, and :func:`encode_text_fast`
runs the causal text tower only up to the longest caption of the batch instead of the full
77-token context; both give the same outputs as open_clip's ``encode_image`` / ``encode_text``
(pinned by tests). :func:`contrastive_loss` is the symmetric InfoNCE (open_clip's ``ClipLoss``,
or with equal captions as positives).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "contrastive_loss",
    "encode_image_fast",
    "encode_text_fast",
]


def encode_image_fast(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``model.encode_image(x)`` of an open_clip ViT with the patch convolution as a matmul.

    The stride = kernel convolution of the patch embedding is the same linear map as a
    product of the unfolded patches with the flattened kernel, several times faster on a CPU.

    Args:
        model: an open_clip ``CLIP`` with a ``VisionTransformer`` (no attentional pooling).
        x: ``[batch, 3, S, S]`` normalised input.

    Returns:
        ``[batch, D]`` unnormalised image embeddings (differentiable).
    """
    visual = model.visual
    conv = visual.conv1
    ph, pw = conv.kernel_size
    b, c, h, w = x.shape
    gh, gw = h // ph, w // pw
    patches = x.reshape(b, c, gh, ph, gw, pw).permute(0, 2, 4, 1, 3, 5).reshape(b, gh * gw, -1)
    tokens = patches @ conv.weight.reshape(conv.weight.shape[0], -1).t()
    if conv.bias is not None:
        tokens = tokens + conv.bias
    cls = visual.class_embedding.to(tokens.dtype).expand(b, 1, -1)
    tokens = torch.cat([cls, tokens], dim=1) + visual.positional_embedding.to(tokens.dtype)
    tokens = visual.ln_pre(visual.patch_dropout(tokens))
    tokens = visual.transformer(tokens)
    pooled, _ = visual._pool(tokens)
    return pooled @ visual.proj if visual.proj is not None else pooled


def encode_text_fast(model: nn.Module, text: torch.Tensor) -> torch.Tensor:
    """``model.encode_text(text)`` computed only up to the longest text of the batch.

    CLIP's text tower is causal and pools the end-of-text token (the argmax id), so tokens
    after it never influence the result: cutting the context there changes nothing.

    Args:
        model: an open_clip ``CLIP`` (causal text transformer, argmax pooling).
        text: ``[batch, context_length]`` token ids.

    Returns:
        ``[batch, D]`` unnormalised text embeddings (differentiable).
    """
    eot = text.argmax(dim=-1)
    length = int(eot.max()) + 1
    text = text[:, :length]
    cast_dtype = model.transformer.get_cast_dtype()
    x = model.token_embedding(text).to(cast_dtype) + model.positional_embedding[:length].to(
        cast_dtype
    )
    x = model.transformer(x, attn_mask=model.attn_mask[:length, :length])
    x = model.ln_final(x)
    x = x[torch.arange(x.shape[0], device=x.device), eot]
    proj = model.text_projection
    if isinstance(proj, nn.Linear):
        return proj(x)
    return x @ proj if proj is not None else x


def contrastive_loss(
    image_features: torch.Tensor,
    text_features: torch.Tensor,
    logit_scale: torch.Tensor,
    caption_ids: torch.Tensor | None = None,
) -> torch.Tensor:
    """Symmetric InfoNCE over a batch of L2-normalised ``[batch, D]`` image / text features.

    Without ``caption_ids`` this is open_clip's ``ClipLoss``: the i-th image and the i-th text
    are the only positives. With ``caption_ids`` ``[batch]`` (UniCL-style), samples that share a
    caption are positives of each other, the target spread evenly over them, so that two crops
    captioned "a photo of a sofa" are not pushed apart; with all ids distinct it equals
    ``ClipLoss`` exactly.
    """
    logits = logit_scale * image_features @ text_features.t()
    if caption_ids is None:
        labels = torch.arange(len(logits), device=logits.device)
        return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.t(), labels))
    same = (caption_ids[:, None] == caption_ids[None, :]).to(logits.dtype)
    target = same / same.sum(dim=1, keepdim=True)
    loss_i = -(target * F.log_softmax(logits, dim=1)).sum(dim=1).mean()
    loss_t = -(target * F.log_softmax(logits.t(), dim=1)).sum(dim=1).mean()
    return 0.5 * (loss_i + loss_t)
