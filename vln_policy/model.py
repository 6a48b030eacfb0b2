"""Neural modules of the lookahead VLN policy (ETPNav-style graph transformer with HNR nodes).

- `InstructionEncoder`: CLIP per-token text features ``[batch, n_tokens, text_dim]`` -> linear
  projection + learned token positions + a small transformer (padding masked) -> word states.
- `NodeEncoder`: a set of view features ``[n, n_views, view_dim]`` with their view angles
  (2-layer transformer with ``[sin, cos]`` view-angle embeddings) -> one node feature
  ``[n, hidden]`` (masked mean of the encoded views). One encoder serves every node kind and
  every candidate representation (12 observed views of a visited node, 12 predicted or real
  views of a candidate, the single view toward a candidate or a lookahead node).
- `CrossModalGraphEncoder`: 4 layers of (cross-attention from nodes to words) -> GASA -> FFN,
  post-norm residuals, with GASA(V) = Softmax(V Wq (V Wk)^T / sqrt(d) + E We) V Wv, ``E`` the
  pairwise map distance matrix projected to a bias per head (``inf`` = unreachable = masked).
- `PolicyModel`: node embedding (feature + position relative to the agent + node type), a stop
  token connected to every node, the graph encoder and a score head; scores of visited and
  padding nodes are ``-inf``.
- `path_branch_scores`: S_path_m = max(S_cand_m, S_lookahead of the nodes whose parent is m).
- Losses: `soft_target_loss` (cross-entropy on path-branch scores against a target
  distribution) and `hard_target_loss` (cross-entropy on node scores against one node), with
  `nearest_candidate_target` and `nearest_unvisited_target` to build the targets.

Index convention: per-episode node indices ``0 .. n_nodes - 1`` (``parent``, the rows of
``distances``); in the score tensors ``[batch, 1 + n_nodes]`` column 0 is STOP and node ``i``
is column ``i + 1``. Node kinds are `vln_policy.graph.NodeKind` values (LOOKAHEAD 0,
CANDIDATE 1, VISITED 2); `STOP_TYPE` (3) is the stop token's type.

Example::

    model = PolicyModel(PolicyConfig())
    words = model.encode_instruction(text_features, text_mask)
    feats = model.encode_views(views, view_mask, view_angles)  # node features [n, hidden]
    out = model(words, text_mask, batch)                     # batch: a `GraphBatch`
    action = out.branch_logits.argmax(dim=1)                 # 0 = STOP, i + 1 = node i
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hnr_taichi import checks
from hnr_taichi.checkpoint import load_checkpoint, save_checkpoint
from vln_policy.graph import NodeKind, TopologicalMap

__all__ = [
    "POLICY_MODEL_NAME",
    "STOP_TYPE",
    "PolicyConfig",
    "GraphSample",
    "GraphBatch",
    "PolicyOutput",
    "collate_graphs",
    "graph_sample_from_map",
    "relative_position_features",
    "instruction_chunks",
    "view_chunk_similarities",
    "InstructionEncoder",
    "NodeEncoder",
    "GASA",
    "CrossModalLayer",
    "CrossModalGraphEncoder",
    "PolicyModel",
    "path_branch_scores",
    "stop_then_branch_log_probs",
    "save_policy",
    "load_policy",
]

logger = logging.getLogger(__name__)

POLICY_MODEL_NAME = "vln_policy"
STOP_TYPE = 3  # node type of the stop token (after NodeKind's 0, 1, 2)
_N_TYPES = 4


def _check_shape(name: str, t: object, shape: Sequence[int | None], what: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor {what}, got {type(t).__name__}")
    ok = t.ndim == len(shape) and all(
        s is None or s == g for s, g in zip(shape, t.shape, strict=True)
    )
    if not ok:
        raise ValueError(f"{name}: expected shape {what}, got {list(t.shape)}")


@dataclass(frozen=True)
class PolicyConfig:
    """Configuration of a `PolicyModel`."""

    hidden_size: int = 256  # width of word, view and node states
    n_layers: int = 4  # cross-modal graph encoder layers (paper: 4)
    n_heads: int = 8  # attention heads (must divide hidden_size)
    ffn_size: int = 1024  # hidden width of the feed-forward blocks
    dropout: float = 0.1  # dropout in every block
    text_dim: int = 128  # size of the CLIP per-token text features (the synthetic CLIP: 128)
    view_dim: int = 512  # size of the CLIP view embeddings (ViT-B/32 and the synthetic CLIP: 512)
    max_instruction_tokens: int = 77  # longest instruction in tokens (CLIP's context length)
    instruction_layers: int = 2  # transformer layers of the instruction encoder
    panorama_layers: int = 2  # transformer layers of the panorama encoder (paper: 2)
    distance_scale: float = 5.0  # metres; distances are divided by it in embeddings and GASA
    debug: bool = False  # value checks that cost a device sync (parents, empty texts on GPU)
    match_head: bool = False  # an instruction-map matching head (the auxiliary loss of training)
    stop_distances: str = "zero"  # GASA distances of the STOP token: "zero" to every node
    # (DUET / ETPNav's padding) or "current": those of the agent's node (STOP = stay there)
    text_similarity: bool = False  # each node gets the CLIP cosine of its views to every
    # chunk of the instruction (max over the views), carried in its feature
    max_chunks: int = 8  # instruction chunks compared with the views (text_similarity)
    similarity_scale: float = 10.0  # cosines are multiplied by it before the projection

    def __post_init__(self) -> None:
        for name, low in (
            ("hidden_size", 1),
            ("n_layers", 1),
            ("n_heads", 1),
            ("ffn_size", 1),
            ("text_dim", 1),
            ("view_dim", 1),
            ("max_instruction_tokens", 1),
            ("instruction_layers", 0),
            ("panorama_layers", 0),
            ("max_chunks", 1),
        ):
            value = checks.integer(name, getattr(self, name), minimum=low, wrong_type=ValueError)
            object.__setattr__(self, name, value)
        checks.divisor("n_heads", self.n_heads, "hidden_size", self.hidden_size)
        checks.number("dropout", self.dropout, minimum=0, below=1, wrong_type=ValueError)
        checks.number(
            "distance_scale",
            self.distance_scale,
            above=0,
            what="a finite number > 0 (m)",
            wrong_type=ValueError,
        )
        checks.one_of("stop_distances", self.stop_distances, ("zero", "current"))
        checks.number("similarity_scale", self.similarity_scale, above=0, wrong_type=ValueError)
        for name in ("debug", "match_head", "text_similarity"):
            checks.flag(name, getattr(self, name), wrong_type=ValueError)


# ----------------------------------------------------------------------------- inputs


def relative_position_features(
    positions: torch.Tensor, agent_position: torch.Tensor, agent_heading: torch.Tensor | float
) -> torch.Tensor:
    """Position of nodes relative to the agent: ``[distance, sin, cos]`` of the direction.

    The direction is ``atan2(dy, dx) - heading`` (counter-clockwise from the agent's heading,
    world frame z up; z is ignored); a node at the agent's position gets ``[0, 0, 1]``.

    Args:
        positions: ``[..., n_nodes, 3]`` world positions (metres).
        agent_position: ``[..., 3]``.
        agent_heading: ``[...]`` radians (or a float).

    Returns:
        ``[..., n_nodes, 3]`` float32: horizontal distance (m), sin and cos of the direction.
    """
    d = positions[..., :2] - agent_position[..., None, :2]
    dist = torch.linalg.vector_norm(d, dim=-1)
    heading = torch.as_tensor(agent_heading, dtype=positions.dtype, device=positions.device)
    angle = torch.atan2(d[..., 1], d[..., 0]) - heading[..., None]
    far = dist > 1e-9
    sin = torch.where(far, torch.sin(angle), torch.zeros_like(angle))
    cos = torch.where(far, torch.cos(angle), torch.ones_like(angle))
    return torch.stack([dist, sin, cos], dim=-1).float()


class GraphSample(NamedTuple):
    """One episode's map at one step, for `collate_graphs`.

    Attributes:
        features: ``[n_nodes, hidden]`` node features (from `PolicyModel.encode_views`).
        kinds: ``[n_nodes]`` int64 `NodeKind` values.
        rel_pos: ``[n_nodes, 3]`` from `relative_position_features`.
        distances: ``[n_nodes, n_nodes]`` map distances (``inf`` unreachable), e.g.
            `TopologicalMap.distance_matrix`.
        parent: ``[n_nodes]`` int64: for a lookahead node, the index of its candidate; -1
            otherwise.
    """

    features: torch.Tensor
    kinds: torch.Tensor
    rel_pos: torch.Tensor
    distances: torch.Tensor
    parent: torch.Tensor


class GraphBatch(NamedTuple):
    """Maps of ``batch`` episodes padded to ``n_nodes`` (see `collate_graphs`).

    Attributes:
        features: ``[batch, n_nodes, hidden]``.
        kinds: ``[batch, n_nodes]`` int64 (padding: 0, masked).
        rel_pos: ``[batch, n_nodes, 3]``.
        distances: ``[batch, n_nodes, n_nodes]`` (padding: ``inf``).
        parent: ``[batch, n_nodes]`` int64 (-1: none).
        mask: ``[batch, n_nodes]`` bool, True for real nodes.
    """

    features: torch.Tensor
    kinds: torch.Tensor
    rel_pos: torch.Tensor
    distances: torch.Tensor
    parent: torch.Tensor
    mask: torch.Tensor


def graph_sample_from_map(
    tmap: TopologicalMap,
    agent_position: object,
    agent_heading: float,
    features: torch.Tensor | None = None,
) -> GraphSample:
    """A `GraphSample` of a `TopologicalMap` as the agent sees it now.

    Args:
        tmap: the map (kinds, positions, map distances; a lookahead node's parent is its
            lowest-id candidate neighbour, -1 if it has none).
        agent_position: ``[3]`` world position.
        agent_heading: radians, counter-clockwise from +x.
        features: ``[n_nodes, hidden]`` node features; default: the map's own features
            stacked (torch tensors keep autograd; a node without a feature gets zeros).

    Returns:
        `GraphSample` on the device of ``features`` (CPU for the map's numpy features).
    """
    if not isinstance(tmap, TopologicalMap):
        raise TypeError(f"tmap: expected TopologicalMap, got {type(tmap).__name__}")
    n = tmap.n_nodes
    if features is None:
        stored = tmap.features()
        ref = next((f for f in stored if f is not None), None)
        if ref is None:
            raise ValueError(
                "features: the map has no node features; pass features [n_nodes, hidden]"
            )
        ref_t = torch.as_tensor(ref)
        features = torch.stack(
            [
                torch.zeros_like(ref_t, dtype=torch.float32)
                if f is None
                else torch.as_tensor(f, dtype=torch.float32).to(ref_t.device)
                for f in stored
            ]
        )
    if not isinstance(features, torch.Tensor) or features.ndim != 2 or features.shape[0] != n:
        shape = (
            list(features.shape) if isinstance(features, torch.Tensor) else type(features).__name__
        )
        raise ValueError(f"features: expected shape [{n}, hidden], got {shape}")
    device = features.device
    kinds = torch.as_tensor(tmap.kinds, dtype=torch.int64, device=device)
    positions = torch.as_tensor(tmap.positions, dtype=torch.float32, device=device)
    agent = torch.as_tensor(np.asarray(agent_position, dtype=np.float32), device=device)
    if agent.shape != (3,):
        raise ValueError(f"agent_position: expected [x, y, z], got shape {list(agent.shape)}")
    parent = torch.full((n,), -1, dtype=torch.int64, device=device)
    for node in tmap.nodes_of_kind(NodeKind.LOOKAHEAD).tolist():
        cands = tmap.neighbours(node, NodeKind.CANDIDATE)
        if cands:
            parent[node] = cands[0]
    return GraphSample(
        features,
        kinds,
        relative_position_features(positions, agent, float(agent_heading)),
        torch.as_tensor(tmap.distance_matrix(), dtype=torch.float32, device=device),
        parent,
    )


def collate_graphs(samples: Sequence[GraphSample]) -> GraphBatch:
    """Pad per-episode maps to one `GraphBatch` (differentiable in the features)."""
    if len(samples) == 0:
        raise ValueError("samples: expected at least one GraphSample, got 0")
    n_max = max(int(s.features.shape[0]) for s in samples)
    dim = int(samples[0].features.shape[-1])
    ref = samples[0].features
    feats, kinds, rel, dist, parent, mask = [], [], [], [], [], []
    for i, s in enumerate(samples):
        n = int(s.features.shape[0])
        _check_shape(f"samples[{i}].features", s.features, (n, dim), f"[{n}, {dim}]")
        _check_shape(f"samples[{i}].kinds", s.kinds, (n,), f"[{n}]")
        _check_shape(f"samples[{i}].rel_pos", s.rel_pos, (n, 3), f"[{n}, 3]")
        _check_shape(f"samples[{i}].distances", s.distances, (n, n), f"[{n}, {n}]")
        _check_shape(f"samples[{i}].parent", s.parent, (n,), f"[{n}]")
        pad = n_max - n
        feats.append(F.pad(s.features.to(ref.dtype), (0, 0, 0, pad)))
        kinds.append(F.pad(s.kinds.long(), (0, pad)))
        rel.append(F.pad(s.rel_pos.float(), (0, 0, 0, pad)))
        dist.append(F.pad(s.distances.float(), (0, pad, 0, pad), value=math.inf))
        parent.append(F.pad(s.parent.long(), (0, pad), value=-1))
        m = torch.zeros(n_max, dtype=torch.bool, device=ref.device)
        m[:n] = True
        mask.append(m)
    return GraphBatch(
        torch.stack(feats),
        torch.stack(kinds).to(ref.device),
        torch.stack(rel).to(ref.device),
        torch.stack(dist).to(ref.device),
        torch.stack(parent).to(ref.device),
        torch.stack(mask),
    )


class PolicyOutput(NamedTuple):
    """Output of `PolicyModel.forward` (column 0 = STOP, column ``i + 1`` = node ``i``).

    Attributes:
        logits: ``[batch, 1 + n_nodes]`` node scores; ``-inf`` for visited and padding nodes.
        branch_logits: ``[batch, 1 + n_nodes]`` path-branch scores: STOP, and for each
            candidate the max over it and its lookahead nodes; ``-inf`` elsewhere.
        states: ``[batch, 1 + n_nodes, hidden]`` final node states.
    """

    logits: torch.Tensor
    branch_logits: torch.Tensor
    states: torch.Tensor


# ----------------------------------------------------------------------------- encoders


_CHUNK_BOUNDARY = re.compile(
    r"[.,;:!?]+|\b(?:and then|after that|then|next|and)\b", flags=re.IGNORECASE
)


def instruction_chunks(text: str, max_chunks: int) -> list[str]:
    """An instruction cut into its steps, for the node-chunk similarities.

    Cuts at punctuation and at the connectives of route instructions ("and", "then", "after
    that", "next"); empty pieces are dropped; beyond ``max_chunks`` the rest is joined into
    the last chunk (the stop step stays in it). A text without a cut is one chunk.

    Example: ``"Exit the office. Turn left at the red sofa, and stop by the lamp."`` ->
    ``["Exit the office", "Turn left at the red sofa", "stop by the lamp"]``.
    """
    checks.text("text", text, strip=True, wrong_type=ValueError)
    max_chunks = checks.integer("max_chunks", max_chunks, minimum=1, wrong_type=ValueError)
    parts = [p.strip() for p in _CHUNK_BOUNDARY.split(text)]
    parts = [p for p in parts if p]
    if not parts:
        return [text.strip()]
    if len(parts) > max_chunks:
        parts = parts[: max_chunks - 1] + [" ".join(parts[max_chunks - 1 :])]
    return parts


def view_chunk_similarities(
    views: torch.Tensor, view_mask: torch.Tensor, chunks: torch.Tensor, chunk_mask: torch.Tensor
) -> torch.Tensor:
    """CLIP cosine of view sets to instruction chunks, max over each set's views.

    Args:
        views: ``[n, n_views, D]`` CLIP view embeddings (normalised here).
        view_mask: ``[n, n_views]`` bool, real views.
        chunks: ``[n_instructions, n_chunks, D]`` chunk text embeddings (normalised here).
        chunk_mask: ``[n_instructions, n_chunks]`` bool, real chunks.

    Returns:
        ``[n, n_instructions, n_chunks]`` float32: ``max_v cos(view_v, chunk)``; 0 for padding
        chunks and for sets without a real view.
    """
    _check_shape("views", views, (None, None, None), "[n, n_views, D]")
    _check_shape("view_mask", view_mask, tuple(views.shape[:2]), f"{list(views.shape[:2])}")
    d = int(views.shape[-1])
    _check_shape("chunks", chunks, (None, None, d), f"[n_instructions, n_chunks, {d}]")
    _check_shape("chunk_mask", chunk_mask, tuple(chunks.shape[:2]), f"{list(chunks.shape[:2])}")
    v = F.normalize(views.float(), dim=-1)
    t = F.normalize(chunks.float(), dim=-1).to(v.device)
    sims = torch.einsum("nvd,ijd->nijv", v, t)
    valid = view_mask.bool()
    sims = sims.masked_fill(~valid[:, None, None, :], -math.inf).amax(dim=-1)
    keep = valid.any(dim=1)[:, None, None] & chunk_mask.bool().to(v.device)[None]
    return torch.where(keep, sims, torch.zeros_like(sims))


class InstructionEncoder(nn.Module):
    """CLIP per-token text features -> word states ``[batch, n_tokens, hidden]``."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_size
        self.proj = nn.Linear(config.text_dim, h)
        self.position = nn.Embedding(config.max_instruction_tokens, h)
        self.norm = nn.LayerNorm(h)
        self.drop = nn.Dropout(config.dropout)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                h, config.n_heads, config.ffn_size, config.dropout, "gelu", batch_first=True
            )
            for _ in range(config.instruction_layers)
        )

    def forward(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Encode an instruction.

        Args:
            features: ``[batch, n_tokens, text_dim]`` (`ClipEncoder.text_token_features`).
            mask: ``[batch, n_tokens]`` bool, True for real tokens; every row needs one.

        Returns:
            ``[batch, n_tokens, hidden]`` (differentiable); padding rows are not meaningful.
        """
        c = self.config
        _check_shape(
            "text_features", features, (None, None, c.text_dim), f"[batch, n_tokens, {c.text_dim}]"
        )
        _check_shape("text_mask", mask, tuple(features.shape[:2]), f"{list(features.shape[:2])}")
        n_tokens = features.shape[1]
        if n_tokens > c.max_instruction_tokens:
            raise ValueError(
                f"text_features: expected at most max_instruction_tokens="
                f"{c.max_instruction_tokens} tokens, got {n_tokens}"
            )
        mask = mask.bool()
        if c.debug or not mask.is_cuda:
            empty = ~mask.any(dim=1)
            if bool(empty.any()):
                rows = torch.nonzero(empty).flatten().tolist()
                raise ValueError(f"text_mask: expected >= 1 real token per row, rows {rows} empty")
        pos = torch.arange(n_tokens, device=features.device)
        x = self.drop(self.norm(self.proj(features.float()) + self.position(pos)[None]))
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=~mask)
        return x


class NodeEncoder(nn.Module):
    """View features with view angles -> one node feature ``[n, hidden]``.

    Each view token is ``LN(W_v view + W_a [sin, cos](angle))``, then ``panorama_layers``
    transformer layers over the valid views, then the masked mean of the valid views.
    """

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        h = config.hidden_size
        self.view_proj = nn.Linear(config.view_dim, h)
        self.angle_proj = nn.Linear(2, h)
        self.norm = nn.LayerNorm(h)
        self.drop = nn.Dropout(config.dropout)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(
                h, config.n_heads, config.ffn_size, config.dropout, "gelu", batch_first=True
            )
            for _ in range(config.panorama_layers)
        )
        self.view_dim = config.view_dim
        self.debug = config.debug

    def forward(
        self, views: torch.Tensor, view_mask: torch.Tensor, view_angles: torch.Tensor
    ) -> torch.Tensor:
        """Encode view sets.

        Args:
            views: ``[n, n_views, view_dim]`` CLIP view embeddings.
            view_mask: ``[n, n_views]`` bool, True for real views (at least one per row).
            view_angles: ``[n, n_views]`` rad, each view's direction relative to the node's
                reference heading (``k * 30 deg`` for a 12-view panorama).

        Returns:
            ``[n, hidden]`` (differentiable); an empty ``n = 0`` gives ``[0, hidden]``.
        """
        _check_shape("views", views, (None, None, self.view_dim), f"[n, n_views, {self.view_dim}]")
        _check_shape("view_mask", view_mask, tuple(views.shape[:2]), f"{list(views.shape[:2])}")
        _check_shape("view_angles", view_angles, tuple(views.shape[:2]), f"{list(views.shape[:2])}")
        mask = view_mask.bool()
        if views.shape[0] == 0:
            return views.new_zeros(0, self.view_proj.out_features)
        if self.debug or not mask.is_cuda:
            if bool((~mask.any(dim=1)).any()):
                raise ValueError("view_mask: expected at least one real view per row")
        ang = torch.stack([torch.sin(view_angles), torch.cos(view_angles)], dim=-1).float()
        x = self.drop(self.norm(self.view_proj(views.float()) + self.angle_proj(ang)))
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=~mask)
        w = mask.float()[..., None]
        return (x * w).sum(dim=1) / w.sum(dim=1).clamp(min=1.0)


# ----------------------------------------------------------------------------- graph encoder


class GASA(nn.Module):
    """Graph-aware self-attention: ``Softmax(V Wq (V Wk)^T / sqrt(d) + E We) V Wv``.

    ``E`` ``[batch, n, n]`` is the pairwise map distance (metres, divided by
    ``distance_scale``); ``We`` maps it to one bias per head (a learned weight and offset).
    Unreachable pairs (``inf``) and padding keys are masked; a node always attends to itself.
    """

    def __init__(self, hidden: int, heads: int, dropout: float, distance_scale: float) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = hidden // heads
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.out = nn.Linear(hidden, hidden)
        self.distance_bias = nn.Linear(1, heads)
        self.drop = nn.Dropout(dropout)
        self.distance_scale = distance_scale

    def forward(self, x: torch.Tensor, distances: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``x`` ``[batch, n, hidden]``, ``distances`` ``[batch, n, n]``, ``mask`` ``[batch, n]``
        -> ``[batch, n, hidden]``."""
        batch, n, hidden = x.shape
        q, k, v = self.qkv(x).reshape(batch, n, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)  # [batch, heads, n, n]
        finite = torch.isfinite(distances)
        e = torch.where(finite, distances, torch.zeros_like(distances)) / self.distance_scale
        bias = self.distance_bias(e[..., None].to(x.dtype)).permute(0, 3, 1, 2)
        eye = torch.eye(n, dtype=torch.bool, device=x.device)
        allowed = (finite & mask[:, None, :]) | eye
        scores = (scores + bias).masked_fill(~allowed[:, None], -math.inf)
        attn = self.drop(torch.softmax(scores, dim=-1))
        return self.out((attn @ v).transpose(1, 2).reshape(batch, n, hidden))


class CrossModalLayer(nn.Module):
    """Cross-attention to words, GASA, FFN; each with a residual and a (post) LayerNorm."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        h = config.hidden_size
        self.cross = nn.MultiheadAttention(h, config.n_heads, config.dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(h)
        self.gasa = GASA(h, config.n_heads, config.dropout, config.distance_scale)
        self.norm2 = nn.LayerNorm(h)
        self.ffn = nn.Sequential(
            nn.Linear(h, config.ffn_size),
            nn.GELU(),
            nn.Dropout(config.dropout),
            nn.Linear(config.ffn_size, h),
        )
        self.norm3 = nn.LayerNorm(h)
        self.drop = nn.Dropout(config.dropout)

    def forward(
        self,
        nodes: torch.Tensor,
        words: torch.Tensor,
        word_mask: torch.Tensor,
        distances: torch.Tensor,
        node_mask: torch.Tensor,
    ) -> torch.Tensor:
        h, _ = self.cross(nodes, words, words, key_padding_mask=~word_mask, need_weights=False)
        nodes = self.norm1(nodes + self.drop(h))
        nodes = self.norm2(nodes + self.drop(self.gasa(nodes, distances, node_mask)))
        return self.norm3(nodes + self.drop(self.ffn(nodes)))


class CrossModalGraphEncoder(nn.Module):
    """``n_layers`` `CrossModalLayer`s."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(CrossModalLayer(config) for _ in range(config.n_layers))

    def forward(
        self,
        nodes: torch.Tensor,
        words: torch.Tensor,
        word_mask: torch.Tensor,
        distances: torch.Tensor,
        node_mask: torch.Tensor,
    ) -> torch.Tensor:
        """``nodes`` ``[batch, n, hidden]``, ``words`` ``[batch, n_tokens, hidden]``,
        ``word_mask`` ``[batch, n_tokens]``, ``distances`` ``[batch, n, n]``, ``node_mask``
        ``[batch, n]`` -> ``[batch, n, hidden]``."""
        for layer in self.layers:
            nodes = layer(nodes, words, word_mask, distances, node_mask)
        return nodes


# ----------------------------------------------------------------------------- scores


def path_branch_scores(
    logits: torch.Tensor, kinds: torch.Tensor, parent: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Path-branch scores ``S_path_m = max(S_cand_m, max_{l: parent[l] = m} S_lookahead_l)``.

    Args:
        logits: ``[batch, n_nodes]`` node scores (differentiable: the gradient goes to the
            argmax of each branch).
        kinds: ``[batch, n_nodes]`` `NodeKind` values.
        parent: ``[batch, n_nodes]`` int64, for each lookahead node the index of its
            candidate (-1 or any value for other nodes: ignored).
        mask: ``[batch, n_nodes]`` bool, real nodes.

    Returns:
        ``[batch, n_nodes]``: the branch score at every real candidate, ``-inf`` elsewhere. A
        lookahead node whose parent is not a real candidate is ignored.
    """
    kinds, mask = kinds.long(), mask.bool()
    n = logits.shape[1]
    neg = torch.full_like(logits, -math.inf)
    is_cand = (kinds == int(NodeKind.CANDIDATE)) & mask
    par = parent.long()
    valid_par = (par >= 0) & (par < n)
    par_c = par.clamp(0, max(n - 1, 0))
    par_is_cand = torch.gather(is_cand, 1, par_c) & valid_par
    is_look = (kinds == int(NodeKind.LOOKAHEAD)) & mask & par_is_cand
    index = torch.where(is_look, par_c, torch.arange(n, device=logits.device)[None].expand_as(par))
    src = torch.where(is_look, logits, neg)
    base = torch.where(is_cand, logits, neg)
    out = base.scatter_reduce(1, index, src, reduce="amax", include_self=True)
    return torch.where(is_cand, out, neg)


def stop_then_branch_log_probs(
    logits: torch.Tensor, branch_logits: torch.Tensor, kinds: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Action log-probabilities in which STOP competes with the candidates only.

    ``P(STOP)`` is the softmax of STOP against the candidate nodes' own scores (one term per
    candidate in every variant, however many lookahead nodes a candidate has); given a move,
    the candidate is chosen by the softmax of the path-branch scores. For a map without
    lookahead nodes this is exactly ``log_softmax(logits)`` (single-view is unchanged); with
    them, lookahead nodes rank the candidates among themselves but cannot raise a move's
    probability over STOP just by being many (the path-branch max over ``1 + k`` scores grows
    with ``k``).

    Args:
        logits: ``[batch, 1 + n_nodes]`` (`PolicyOutput.logits`: STOP, then node scores).
        branch_logits: ``[batch, 1 + n_nodes]`` (`PolicyOutput.branch_logits`).
        kinds: ``[batch, n_nodes]`` `NodeKind` values.
        mask: ``[batch, n_nodes]`` real nodes.

    Returns:
        ``[batch, 1 + n_nodes]`` log-probabilities (``-inf`` at non-candidates; a map without
        candidates puts all mass on STOP). Usable wherever the branch logits are (their
        ``log_softmax`` is themselves).
    """
    if logits.shape != branch_logits.shape or logits.shape[1] != kinds.shape[1] + 1:
        raise ValueError(
            f"branch_logits: expected the shape of logits {list(logits.shape)} = [batch, 1 + "
            f"{kinds.shape[1]}], got {list(branch_logits.shape)}"
        )
    is_cand = (kinds.long() == int(NodeKind.CANDIDATE)) & mask.bool()
    neg = torch.full_like(logits[:, 1:], -math.inf)
    first = torch.cat([logits[:, :1], torch.where(is_cand, logits[:, 1:], neg)], dim=1)
    first = torch.log_softmax(first, dim=1)
    log_stop = first[:, :1]
    any_cand = is_cand.any(dim=1, keepdim=True)
    safe = torch.where(any_cand, first[:, 1:], torch.zeros_like(neg))
    log_move = torch.logsumexp(safe, dim=1, keepdim=True)
    branch = torch.where(is_cand, branch_logits[:, 1:], neg)
    branch = torch.where(any_cand, branch, torch.zeros_like(neg))
    choice = torch.log_softmax(branch, dim=1)
    moves = torch.where(is_cand & any_cand, log_move + choice, neg)
    return torch.cat([torch.where(any_cand, log_stop, torch.zeros_like(log_stop)), moves], 1)


# ----------------------------------------------------------------------------- model


class PolicyModel(nn.Module):
    """Cross-modal graph policy: instruction + map -> node and path-branch scores."""

    def __init__(self, config: PolicyConfig | None = None) -> None:
        super().__init__()
        config = PolicyConfig() if config is None else config
        if not isinstance(config, PolicyConfig):
            raise TypeError(f"config: expected PolicyConfig, got {type(config).__name__}")
        self.config = config
        h = config.hidden_size
        self.instruction_encoder = InstructionEncoder(config)
        self.panorama_encoder = NodeEncoder(config)
        self.feature_proj = nn.Linear(h, h)
        self.position_proj = nn.Linear(3, h)
        self.type_embedding = nn.Embedding(_N_TYPES, h)
        self.stop_feature = nn.Parameter(torch.zeros(h))
        self.node_norm = nn.LayerNorm(h)
        self.node_drop = nn.Dropout(config.dropout)
        self.graph_encoder = CrossModalGraphEncoder(config)
        self.score_head = nn.Sequential(
            nn.Linear(h, h), nn.GELU(), nn.LayerNorm(h), nn.Dropout(config.dropout), nn.Linear(h, 1)
        )
        self.match_head = (
            nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.LayerNorm(h), nn.Linear(h, 1))
            if config.match_head
            else None
        )
        # text_similarity: [cosine, cosine - the map's best cosine] per chunk -> hidden
        self.similarity_proj = (
            nn.Linear(2 * config.max_chunks, h) if config.text_similarity else None
        )

    def feature_size(self, n_instructions: int = 0) -> int:
        """Width of the node features `encode_views` returns: ``hidden_size``, plus
        ``n_instructions * max_chunks`` chunk similarities with ``text_similarity``."""
        c = self.config
        return c.hidden_size + (n_instructions * c.max_chunks if c.text_similarity else 0)

    def instruction_match(self, states: torch.Tensor) -> torch.Tensor:
        """Logit ``[batch]`` that the instruction describes the map the states were computed
        on, read from the STOP token's final state (it attends to every word and every node).

        Raises:
            ValueError: the model was built without ``PolicyConfig.match_head``.
        """
        if self.match_head is None:
            raise ValueError("match_head: this PolicyModel was built with match_head=False")
        return self.match_head(states[:, 0]).squeeze(-1)

    def encode_instruction(self, features: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """`InstructionEncoder`: ``[batch, n_tokens, text_dim]`` -> ``[batch, n_tokens, hidden]``.

        See `InstructionEncoder.forward`.
        """
        return self.instruction_encoder(features, mask)

    def encode_views(
        self,
        views: torch.Tensor,
        view_mask: torch.Tensor,
        view_angles: torch.Tensor,
        chunks: torch.Tensor | None = None,
        chunk_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """`NodeEncoder`: ``[n, n_views, view_dim]`` -> node features.

        Without ``text_similarity``: ``[n, hidden]``. With it, ``chunks`` ``[n_instructions,
        max_chunks, view_dim]`` (unit CLIP text embeddings of the chunks of every instruction
        the nodes may be scored with, e.g. the batch's) and ``chunk_mask`` ``[n_instructions,
        max_chunks]`` are needed, and the feature is the encoded ``[n, hidden]`` followed by
        `view_chunk_similarities` flattened, ``[n, hidden + n_instructions * max_chunks]``.
        """
        encoded = self.panorama_encoder(views, view_mask, view_angles)
        c = self.config
        if not c.text_similarity:
            if chunks is not None:
                raise ValueError("chunks: this policy was built with text_similarity=False")
            return encoded
        if chunks is None or chunk_mask is None:
            raise ValueError(
                "chunks: a text_similarity policy encodes nodes with the instruction chunks' "
                "embeddings (chunks and chunk_mask)"
            )
        sims = view_chunk_similarities(views.detach(), view_mask, chunks, chunk_mask)
        flat = sims.reshape(sims.shape[0], sims.shape[1] * sims.shape[2])
        return torch.cat([encoded, flat.to(encoded.dtype)], dim=1)

    def forward(
        self,
        words: torch.Tensor,
        word_mask: torch.Tensor,
        graph: GraphBatch,
        instruction_index: torch.Tensor | None = None,
    ) -> PolicyOutput:
        """Score the nodes of a batch of maps.

        Args:
            words: ``[batch, n_tokens, hidden]`` from `encode_instruction`.
            word_mask: ``[batch, n_tokens]`` bool, real tokens.
            graph: `GraphBatch` ``[batch, n_nodes, ...]`` (features from `encode_views`).
            instruction_index: with ``text_similarity`` (needed): ``[batch]`` int64, which of
                the instructions the node features were encoded with (`encode_views`'s
                ``chunks``) each row's words are.

        Returns:
            `PolicyOutput` with the stop token at column 0 (connected to every node: map
            distance 0).
        """
        c = self.config
        if not isinstance(graph, GraphBatch):
            raise TypeError(f"graph: expected GraphBatch, got {type(graph).__name__}")
        batch, n = graph.mask.shape
        h = c.hidden_size
        _check_shape("words", words, (batch, None, h), f"[{batch}, n_tokens, {h}]")
        _check_shape("word_mask", word_mask, tuple(words.shape[:2]), f"{list(words.shape[:2])}")
        j = c.max_chunks
        width = int(graph.features.shape[-1]) if graph.features.ndim == 3 else -1
        n_instr = max(1, (width - h) // j) if c.text_similarity else 0
        f = self.feature_size(n_instr)
        what = f"[{batch}, {n}, {h}" + (f" + n_instructions * {j}]" if c.text_similarity else "]")
        _check_shape("graph.features", graph.features, (batch, n, f), what)
        _check_shape("graph.distances", graph.distances, (batch, n, n), f"[{batch}, {n}, {n}]")
        _check_shape("graph.rel_pos", graph.rel_pos, (batch, n, 3), f"[{batch}, {n}, 3]")
        if c.debug:
            bad = (graph.kinds == int(NodeKind.LOOKAHEAD)) & graph.mask & (graph.parent < 0)
            if bool(bad.any()):
                raise ValueError("graph.parent: expected a candidate index for every lookahead")
        device = graph.features.device
        mask = graph.mask.bool()
        rel = graph.rel_pos.float() * torch.tensor(
            [1.0 / c.distance_scale, 1.0, 1.0], device=device
        )
        nodes = (
            self.feature_proj(graph.features[..., :h].float())
            + self.position_proj(rel)
            + self.type_embedding(graph.kinds.long().clamp(0, _N_TYPES - 1))
        )
        near = graph.rel_pos[..., 0].float().masked_fill(~mask, math.inf)
        cur = near.argmin(dim=1)  # the agent's node: the real node nearest the agent
        stop_sim = None
        if self.similarity_proj is not None:
            if instruction_index is None:
                raise ValueError(
                    "instruction_index: a text_similarity policy needs the instruction each row "
                    "scores with ([batch] int64)"
                )
            _check_shape("instruction_index", instruction_index, (batch,), f"[{batch}]")
            if (
                batch
                and not 0 <= int(instruction_index.min()) <= int(instruction_index.max()) < n_instr
            ):
                raise ValueError(
                    f"instruction_index: expected indices below the {n_instr} instructions the "
                    f"node features carry, got {instruction_index.tolist()}"
                )
            table = graph.features[..., h:].float().reshape(batch, n, n_instr, j)
            rows = instruction_index.long().to(device)[:, None, None, None].expand(batch, n, 1, j)
            sims = table.gather(2, rows).squeeze(2)  # [batch, n, max_chunks]
            best = sims.masked_fill(~mask[..., None], -math.inf).amax(dim=1, keepdim=True)
            best = torch.nan_to_num(best, neginf=0.0)
            rel_sims = torch.where(mask[..., None], sims - best, torch.zeros_like(sims))
            sim_feat = self.similarity_proj(torch.cat([sims, rel_sims], -1) * c.similarity_scale)
            nodes = nodes + sim_feat
            stop_sim = sim_feat[torch.arange(batch, device=device), cur]  # STOP: stay here
        stop = (
            self.stop_feature
            + self.position_proj(torch.tensor([0.0, 0.0, 1.0], device=device))
            + self.type_embedding.weight[STOP_TYPE]
        )
        stop = stop.expand(batch, 1, h)
        if stop_sim is not None:
            stop = stop + stop_sim[:, None]
        x = torch.cat([stop, nodes], dim=1)
        x = self.node_drop(self.node_norm(x))
        full_mask = torch.cat([torch.ones(batch, 1, dtype=torch.bool, device=device), mask], 1)
        dist = F.pad(graph.distances.float(), (1, 0, 1, 0), value=0.0)  # stop: 0 to every node
        stop_row = torch.zeros_like(graph.distances[:, 0].float())
        if c.stop_distances == "current":  # the agent's node
            stop_row = graph.distances.float()[torch.arange(batch, device=device), cur]
            stop_row = torch.nan_to_num(stop_row, posinf=0.0)
        dist[:, 1:, 0] = torch.where(mask, stop_row, math.inf)
        dist[:, 0, 1:] = torch.where(mask, stop_row, math.inf)
        states = self.graph_encoder(x, words, word_mask.bool(), dist, full_mask)
        raw = self.score_head(states).squeeze(-1)  # [batch, 1 + n]
        scorable = mask & (graph.kinds != int(NodeKind.VISITED))
        node_logits = raw[:, 1:].masked_fill(~scorable, -math.inf)
        logits = torch.cat([raw[:, :1], node_logits], dim=1)
        branch = path_branch_scores(node_logits, graph.kinds, graph.parent, mask)
        branch_logits = torch.cat([raw[:, :1], branch], dim=1)
        return PolicyOutput(logits, branch_logits, states)


# ----------------------------------------------------------------------------- checkpoints


def save_policy(path: str | Path, model: PolicyModel, extra_state: dict | None = None) -> Path:
    """Save ``model`` (config + state_dict, plus ``extra_state`` entries) as a
    ``"vln_policy"`` checkpoint."""
    if not isinstance(model, PolicyModel):
        raise TypeError(f"model: expected PolicyModel, got {type(model).__name__}")
    state = {"model": model.state_dict(), **(extra_state or {})}
    return save_checkpoint(path, POLICY_MODEL_NAME, model.config, state)


def load_policy(path: str | Path, map_location: str | torch.device = "cpu") -> PolicyModel:
    """Load a `PolicyModel` saved by `save_policy` (eval mode); ValueError for another
    model's checkpoint."""
    ckpt = load_checkpoint(path, expected_model=POLICY_MODEL_NAME, map_location=map_location)
    model = PolicyModel(PolicyConfig(**ckpt.config))
    model.load_state_dict(ckpt.state["model"])
    return model.eval()
