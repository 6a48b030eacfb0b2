"""The networks of HNR: MLP_feature, MLP_rgbd, the view encoder and the panorama encoder."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import HNRConfig

__all__ = ["DENSITY_BIAS", "FeatureMLP", "PanoramaEncoder", "RGBDMLP", "ViewEncoder"]

#: initial bias of the density outputs (per metre): about 0.5 opacity over 1.5 m of samples
DENSITY_BIAS = 0.5


def _hidden(width: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    for _ in range(layers):
        mods += [nn.Linear(width, width), nn.ReLU()]
    return nn.Sequential(*mods)


class FeatureMLP(nn.Module):
    """MLP_feature: ``{g_k (+) q_k}_{k=1..K}`` -> latent ``r_n [D]`` and density ``sigma_n``.

    ``K * D -> width`` + LayerNorm + ReLU, ``layers`` hidden ``width -> width`` ReLU layers,
    ``width -> D + 1``; the density is ``ReLU`` of the last output (the authors' choice),
    whose bias starts at :data:`DENSITY_BIAS`.
    Paper sizes: 2048 -> 512 + LN, 8 x 512, 513 out.
    """

    def __init__(self, feature_dim: int, k: int, width: int, layers: int):
        super().__init__()
        self.feature_dim = feature_dim
        self.k = k
        self.input = nn.Linear(k * feature_dim, width)
        self.input_norm = nn.LayerNorm(width)
        self.hidden = _hidden(width, layers)
        self.output = nn.Linear(width, feature_dim + 1)
        with torch.no_grad():  # start with some density everywhere (a dead ReLU learns nothing)
            self.output.bias[feature_dim] = DENSITY_BIAS

    def forward(self, neighbors: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``neighbors [n_samples, K, D]`` -> ``latent [n_samples, D]``, ``sigma [n_samples]``."""
        x = neighbors.reshape(neighbors.shape[0], self.k * self.feature_dim)
        return self.head(self.input(x))

    def head(self, pre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Everything after the input Linear: ``pre [n_samples, width]`` (its output) ->
        ``latent [n_samples, D]``, ``sigma [n_samples]``."""
        x = F.relu(self.input_norm(pre))
        out = self.output(self.hidden(x))
        return out[:, : self.feature_dim], F.relu(out[:, self.feature_dim])

    def hidden_head(self, pre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`head` without the latent's output rows: ``pre [n_samples, width]`` ->
        ``hidden [n_samples, width]`` (the last hidden layer's output) and ``sigma
        [n_samples]``. The latent is affine in ``hidden``, so a weighted sum of latents is
        :meth:`latent_of` the same weighted sum of hiddens (``width`` channels, not ``D``)."""
        h = self.hidden(F.relu(self.input_norm(pre)))
        d = self.feature_dim
        sigma = F.linear(h, self.output.weight[d : d + 1], self.output.bias[d : d + 1])
        return h, F.relu(sigma[:, 0])

    def latent_of(self, hidden_sum: torch.Tensor, weight_sum: torch.Tensor) -> torch.Tensor:
        """``sum_n w_n r_n`` ``[n, D]`` from ``hidden_sum = sum_n w_n h_n`` ``[n, width]`` and
        ``weight_sum = sum_n w_n`` ``[n]`` (the latent ``r_n = W h_n + b`` is affine in
        :meth:`hidden_head`'s ``h_n``)."""
        d = self.feature_dim
        bias = self.output.bias[:d].to(hidden_sum.dtype)
        out = F.linear(hidden_sum, self.output.weight[:d].to(hidden_sum.dtype))
        return out + weight_sum.to(hidden_sum.dtype)[:, None] * bias


class RGBDMLP(nn.Module):
    """MLP_rgbd: colour ``c_n [3]`` and density ``sigma_hat_n`` of a ray sample.

    Inputs: the K nearest features (``g_k (+) q_k``, ``[n, K, D]``) and the ``n_rgb`` nearest RGB
    points (colour, position relative to the sample rotated into the ray heading and scaled by
    the RGB radius, and a valid flag: ``[n, n_rgb, 7]``). Each group is projected to ``width``
    with a Linear + LayerNorm; their sum goes through ``layers`` ReLU layers to 4 outputs
    (sigmoid colour, ReLU density).
    """

    def __init__(self, feature_dim: int, k: int, n_rgb: int, width: int, layers: int):
        super().__init__()
        self.feature_dim = feature_dim
        self.k = k
        self.n_rgb = n_rgb
        self.feature_input = nn.Linear(k * feature_dim, width)
        self.feature_norm = nn.LayerNorm(width)
        self.rgb_input = nn.Linear(n_rgb * 7, width)
        self.rgb_norm = nn.LayerNorm(width)
        self.hidden = _hidden(width, layers)
        self.output = nn.Linear(width, 4)
        with torch.no_grad():
            self.output.bias[3] = DENSITY_BIAS

    def forward(
        self, neighbors: torch.Tensor, rgb_points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``neighbors [n, K, D]``, ``rgb_points [n, n_rgb, 7]`` -> ``colour [n, 3]``,
        ``sigma [n]``."""
        n = neighbors.shape[0]
        return self.head(
            self.feature_input(neighbors.reshape(n, self.k * self.feature_dim)), rgb_points
        )

    def head(
        self, feature_pre: torch.Tensor, rgb_points: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Everything after the feature input Linear (``feature_pre [n, width]``, its output)."""
        n = feature_pre.shape[0]
        f = self.feature_norm(feature_pre)
        c = self.rgb_norm(self.rgb_input(rgb_points.reshape(n, self.n_rgb * 7)))
        out = self.output(self.hidden(F.relu(f + c)))
        return torch.sigmoid(out[:, :3]), F.relu(out[:, 3])


def _transformer(d: int, heads: int, ffn: int, dropout: float, layers: int) -> nn.Module:
    layer = nn.TransformerEncoderLayer(
        d,
        heads,
        ffn,
        dropout=dropout,
        activation="gelu",
        batch_first=True,
        norm_first=False,  # post-norm, as the authors' view encoder
    )
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


class _TokenEncoder(nn.Module):
    """Shared body: optional projection D -> d, learned positions, transformer, d -> D."""

    def __init__(self, cfg: HNRConfig, n_tokens: int, layers: int):
        super().__init__()
        d, big_d = cfg.view_dim, cfg.feature_dim
        self.input_norm = nn.LayerNorm(big_d)
        self.project_in = nn.Linear(big_d, d) if d != big_d else nn.Identity()
        self.position = nn.Parameter(torch.zeros(n_tokens, d))
        nn.init.normal_(self.position, std=0.02)
        self.transformer = _transformer(d, cfg.view_heads, cfg.view_ffn, cfg.dropout, layers)
        self.project_out = nn.Linear(d, big_d) if d != big_d else nn.Identity()


class ViewEncoder(_TokenEncoder):
    """View encoder: ``H x W`` region features plus a learned view token -> a transformer.

    The region features are normalised (LayerNorm), projected to ``view_dim`` when it differs
    from D, given a learned positional embedding (one per token, the view token first) and
    encoded by a post-norm transformer (paper: 4 layers, d 512, 8 heads, FFN 2048, GELU).
    """

    def __init__(self, cfg: HNRConfig):
        super().__init__(cfg, cfg.n_regions + 1, cfg.view_layers)
        self.view_token = nn.Parameter(torch.zeros(cfg.view_dim))
        nn.init.normal_(self.view_token, std=0.02)

    def forward(self, regions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``regions [n_views, n_regions, D]`` -> encoded ``[n_views, n_regions, D]`` and view
        features ``[n_views, D]``."""
        x = self.project_in(self.input_norm(regions))
        token = self.view_token.to(x.dtype).expand(x.shape[0], 1, -1)
        x = torch.cat([token, x], dim=1) + self.position.to(x.dtype)
        x = self.project_out(self.transformer(x))
        return x[:, 1:], x[:, 0]


class PanoramaEncoder(_TokenEncoder):
    """Panorama encoder: the 12 predicted view features of a candidate, with a learned
    positional embedding per view (heading order), through a transformer (paper: 2 layers)."""

    def __init__(self, cfg: HNRConfig):
        super().__init__(cfg, cfg.n_pano_views, cfg.pano_layers)
        self.n_views = cfg.n_pano_views

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        """``views [batch, n_pano_views, D]`` -> ``[batch, n_pano_views, D]``."""
        if views.dim() != 3 or views.shape[1] != self.n_views:
            raise ValueError(
                f"views: expected shape [batch, {self.n_views}, D], got {tuple(views.shape)}"
            )
        x = self.project_in(self.input_norm(views)) + self.position.to(views.dtype)
        return self.project_out(self.transformer(x))
