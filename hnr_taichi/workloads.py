"""Seeded synthetic inputs shaped like HNR's: indoor-like point clouds and panorama rays.

Used by the kernel benchmark and the tests, so both measure the same kind of data: points lie
on surfaces (floor, ceiling, walls, room dividers and furniture boxes) as a lifted feature or
RGB cloud does, not uniformly in a volume.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def indoor_cloud(
    n_points: int,
    *,
    size: tuple[float, float, float] = (20.0, 20.0, 3.0),
    n_boxes: int = 40,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """``[n_points, 3]`` points on the surfaces of a house-like box of ``size`` metres.

    Surfaces: floor, ceiling, outer walls, a 4 x 4 grid of interior walls with door gaps, and
    ``n_boxes`` furniture boxes (0.3 to 2 m). Points are spread by surface area.
    """
    if n_points < 0:
        raise ValueError(f"n_points: expected an int >= 0, got {n_points}")
    sx, sy, sz = (float(v) for v in size)
    if not (sx >= 8.0 and sy >= 8.0 and sz > 0.2):
        raise ValueError(
            f"size: expected at least 8 m in x and y (a 4 x 4 grid of rooms, each wall with a "
            f"1 m door gap) and a height above 0.2 m, got {tuple(size)}"
        )
    rng = np.random.default_rng(seed)
    # each rectangle: origin, edge u, edge v (3-vectors)
    rects: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def rect(o, u, v):
        rects.append((np.asarray(o, float), np.asarray(u, float), np.asarray(v, float)))

    rect([0, 0, 0], [sx, 0, 0], [0, sy, 0])
    rect([0, 0, sz], [sx, 0, 0], [0, sy, 0])
    for x in (0.0, sx):
        rect([x, 0, 0], [0, sy, 0], [0, 0, sz])
    for y in (0.0, sy):
        rect([0, y, 0], [sx, 0, 0], [0, 0, sz])
    # interior walls at quarter lines, each with a 1 m door gap
    for i in (1, 2, 3):
        x = sx * i / 4
        for j in range(4):
            y0, y1 = sy * j / 4, sy * (j + 1) / 4
            gap = rng.uniform(y0 + 0.5, y1 - 1.5)
            rect([x, y0, 0], [0, gap - y0, 0], [0, 0, sz])
            rect([x, gap + 1.0, 0], [0, y1 - gap - 1.0, 0], [0, 0, sz])
        y = sy * i / 4
        for j in range(4):
            x0, x1 = sx * j / 4, sx * (j + 1) / 4
            gap = rng.uniform(x0 + 0.5, x1 - 1.5)
            rect([x0, y, 0], [gap - x0, 0, 0], [0, 0, sz])
            rect([gap + 1.0, y, 0], [x1 - gap - 1.0, 0, 0], [0, 0, sz])
    for _ in range(n_boxes):
        w, d, h = rng.uniform(0.3, 2.0, size=3)
        h = min(h, sz - 0.1)
        x0 = rng.uniform(0.1, sx - w - 0.1)
        y0 = rng.uniform(0.1, sy - d - 0.1)
        rect([x0, y0, h], [w, 0, 0], [0, d, 0])
        rect([x0, y0, 0], [w, 0, 0], [0, 0, h])
        rect([x0, y0 + d, 0], [w, 0, 0], [0, 0, h])
        rect([x0, y0, 0], [0, d, 0], [0, 0, h])
        rect([x0 + w, y0, 0], [0, d, 0], [0, 0, h])
    areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v in rects])
    which = rng.choice(len(rects), size=n_points, p=areas / areas.sum())
    ab = rng.random((n_points, 2))
    o = np.stack([rects[i][0] for i in range(len(rects))])[which]
    u = np.stack([rects[i][1] for i in range(len(rects))])[which]
    v = np.stack([rects[i][2] for i in range(len(rects))])[which]
    pts = o + ab[:, :1] * u + ab[:, 1:] * v
    return torch.from_numpy(pts).to(dtype)


def panorama_rays(
    n_views: int = 12,
    grid: int = 7,
    *,
    position: tuple[float, float, float] = (2.5, 2.5, 1.25),
    heading: float = 0.0,
    hfov_deg: float = 90.0,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays through the centres of ``grid x grid`` regions of ``n_views`` views 30 deg apart.

    Returns ``origins [n_views * grid * grid, 3]`` and unit ``directions`` (same shape), view k
    looking at ``heading + k * 30 deg`` (counter-clockwise, z up), pixel rows top to bottom.
    """
    f = 1.0 / math.tan(math.radians(hfov_deg) / 2.0)
    c = (torch.arange(grid, dtype=torch.float64) + 0.5) / grid * 2.0 - 1.0
    vv, uu = torch.meshgrid(c, c, indexing="ij")
    # camera frame: x forward, y left, z up
    cam = torch.stack([torch.full_like(uu, f), -uu, -vv], -1).reshape(-1, 3)
    dirs = []
    for k in range(n_views):
        yaw = heading + math.radians(30.0 * k)
        cz, sz = math.cos(yaw), math.sin(yaw)
        rot = torch.tensor([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        dirs.append(cam @ rot.T)
    d = torch.cat(dirs)
    d = d / d.norm(dim=1, keepdim=True)
    o = torch.tensor(position, dtype=torch.float64).expand_as(d)
    return o.to(dtype).contiguous(), d.to(dtype).contiguous()


def random_rays(
    n_rays: int,
    *,
    size: tuple[float, float, float] = (20.0, 20.0, 3.0),
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``n_rays`` rays from random camera positions (1.25 m up) inside the house, level-ish."""
    g = torch.Generator().manual_seed(seed)
    o = torch.rand((n_rays, 3), generator=g, dtype=torch.float64)
    o = o * torch.tensor([size[0] - 1.0, size[1] - 1.0, 0.0], dtype=torch.float64) + 0.5
    o[:, 2] = 1.25
    yaw = torch.rand(n_rays, generator=g, dtype=torch.float64) * 2 * math.pi
    pitch = (torch.rand(n_rays, generator=g, dtype=torch.float64) - 0.5) * math.pi / 2
    d = torch.stack(
        [torch.cos(yaw) * torch.cos(pitch), torch.sin(yaw) * torch.cos(pitch), torch.sin(pitch)], -1
    )
    return o.to(dtype), d.to(dtype)
