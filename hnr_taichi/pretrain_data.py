"""The data of HNR pre-training: viewpoints of the training houses and the episodes over them.

Holds :class:`HouseViews` (one house: its world, fixed navigable viewpoints at least
``node_spacing`` apart, the graph of candidates ``min_move`` to ``max_move`` metres away along a
straight navigable segment, and the cached CLIP encodings and lifted clouds of the panoramas at
its viewpoints), :class:`Batch` (one navigation step's supervision: the agent's clouds, the
future-view cameras and their CLIP targets) and :class:`EpisodeSampler` (seeded random-walk
episodes over a rank's houses, with the state for an exact resume). The loop that consumes them
is :func:`hnr_taichi.pretrain.pretrain`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn.functional as F

from . import geometry
from .feature_cloud import FeatureCloud, RGBPointCloud, lift_features

if TYPE_CHECKING:
    from .pretrain import PretrainConfig

__all__ = ["Batch", "EpisodeSampler", "HouseViews"]


# ----------------------------------------------------------------------------- viewpoints


@dataclass
class _NodeObservation:
    cloud: FeatureCloud  # lifted grid features of the 12 views (float16 features)
    embeddings: torch.Tensor  # [12, D] whole-view embeddings
    rgb_positions: torch.Tensor  # [n, 3] RGB points (float32)
    rgb_colours: torch.Tensor  # [n, 3] in [0, 1]


class HouseViews:
    """One training (or held-out) house: its world, viewpoints, candidate graph and the cached
    CLIP encodings of the panoramas at its viewpoints.

    Viewpoints and headings depend on the house seed only (not on the training RNG), so caches
    rebuilt after a resume are identical.
    """

    def __init__(
        self,
        seed: int,
        cfg: PretrainConfig,
        encoder: Any,
        world: Any | None = None,
    ) -> None:
        from .world import World

        self.seed = int(seed)
        self.cfg = cfg
        self.encoder = encoder
        self.world = world if world is not None else World.from_seed(self.seed, cfg.n_rooms)
        rng = np.random.default_rng([self.seed, 7919])
        self.nodes = self._sample_nodes(rng)
        self.headings = rng.uniform(0.0, 2.0 * math.pi, len(self.nodes))
        self.neighbors = self._build_graph()
        self.starts = [i for i, nb in enumerate(self.neighbors) if len(nb)]
        if not self.starts:
            raise ValueError(
                f"house seed {self.seed}: no two viewpoints {cfg.min_move}-{cfg.max_move} m "
                f"apart along a navigable segment; try more nodes_per_house"
            )
        self._cache: dict[int, _NodeObservation] = {}

    def _sample_nodes(self, rng: np.random.Generator) -> np.ndarray:
        cfg = self.cfg
        pool = self.world.sample_navigable_point(rng, 20 * cfg.nodes_per_house)
        kept: list[np.ndarray] = []
        for p in pool:
            if all(np.linalg.norm(p[:2] - q[:2]) >= cfg.node_spacing for q in kept):
                kept.append(p)
                if len(kept) == cfg.nodes_per_house:
                    break
        return np.stack(kept)

    def _build_graph(self) -> list[np.ndarray]:
        cfg = self.cfg
        occ = self.world.occupancy
        xy = self.nodes[:, :2]
        dist = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        out: list[list[int]] = [[] for _ in range(len(xy))]
        for i in range(len(xy)):
            for j in range(i + 1, len(xy)):
                if cfg.min_move <= dist[i, j] <= cfg.max_move and occ.segment_navigable(
                    xy[i], xy[j]
                ):
                    out[i].append(j)
                    out[j].append(i)
        return [np.asarray(sorted(o), np.int64) for o in out]

    def panorama_poses(self, node: int) -> torch.Tensor:
        """``[12, 4, 4]`` camera-to-world of the panorama at viewpoint ``node``."""
        return geometry.panorama_poses(
            torch.as_tensor(self.nodes[node], dtype=torch.float64),
            torch.as_tensor(float(self.headings[node]), dtype=torch.float64),
        ).to(torch.float32)

    def observe(self, node: int) -> _NodeObservation:
        """The (cached) CLIP encoding and lifted cloud of the panorama at ``node``."""
        obs = self._cache.get(node)
        if obs is not None:
            return obs
        cfg = self.cfg
        res = cfg.render_resolution
        pano = self.world.render_panorama(
            self.nodes[node], float(self.headings[node]), resolution=res, ids=False
        )
        feats = self.encoder.encode_views(torch.from_numpy(pano.rgb))
        poses = self.panorama_poses(node)
        g = feats.grid.shape[1]
        depth = torch.from_numpy(pano.depth)
        if res % g == 0:
            depth = geometry.downsize_depth(depth, g, g)
        cloud = lift_features(feats.grid, depth, poses, step=0)
        cloud.features = cloud.features.to(torch.float16)
        lifted = RGBPointCloud.from_views(pano.rgb, pano.depth, poses, stride=cfg.rgb_stride)
        obs = _NodeObservation(cloud, feats.embedding, lifted.positions, lifted.colours)
        self._cache[node] = obs
        return obs

    def path_clouds(self, path: Sequence[int]) -> tuple[FeatureCloud, RGBPointCloud]:
        """The feature cloud and RGB cloud of the panoramas observed along ``path``."""
        obs = [self.observe(n) for n in path]
        feats = torch.cat([o.cloud.features for o in obs]).float()
        cloud = FeatureCloud(
            feats,
            torch.cat([o.cloud.positions for o in obs]),
            torch.cat([o.cloud.yaw for o in obs]),
            torch.cat([o.cloud.size for o in obs]),
            torch.cat([torch.full_like(o.cloud.step, t) for t, o in enumerate(obs)]),
        )
        rgb = RGBPointCloud(
            torch.cat([o.rgb_positions for o in obs]), torch.cat([o.rgb_colours for o in obs])
        )
        return cloud, rgb


# ----------------------------------------------------------------------------- episodes


@dataclass
class Batch:
    """One navigation step's supervision (``n_views`` future views)."""

    cloud: FeatureCloud  # the agent's feature cloud so far
    rgb_cloud: RGBPointCloud  # RGB points of the observed panoramas
    poses: torch.Tensor  # [n_views, 4, 4] future-view cameras
    target_views: torch.Tensor  # [n_views, D] CLIP embeddings of the real future views
    target_regions: torch.Tensor  # [n_views, n_regions_total, D] crop embeddings (0 if unused)
    region_mask: torch.Tensor  # [n_views, n_regions_total] bool: supervised regions
    target_rgb: torch.Tensor | None  # [n_views, r, r, 3] in [0, 1]
    target_depth: torch.Tensor | None  # [n_views, r, r] metres
    house: int  # house seed
    n_points: int  # points of the feature cloud


class EpisodeSampler:
    """Random-walk episodes over the viewpoints of a rank's houses (seeded, resumable)."""

    def __init__(
        self,
        cfg: PretrainConfig,
        encoder: Any,
        house_seeds: Sequence[int],
        rng_seed: Sequence[int],
    ) -> None:
        if not house_seeds:
            raise ValueError("house_seeds: expected at least one training house for this rank")
        self.cfg = cfg
        self.encoder = encoder
        self.house_seeds = list(house_seeds)
        self.rng = np.random.default_rng(list(rng_seed))
        self._houses: dict[int, HouseViews] = {}
        self.episode: dict[str, Any] | None = None  # {"house": i, "path": [...], "t": int}
        self.view_sum: torch.Tensor | None = None
        self.region_sum: torch.Tensor | None = None
        self.view_count = 0
        self.region_count = 0

    def house(self, index: int) -> HouseViews:
        if index not in self._houses:
            self._houses[index] = HouseViews(self.house_seeds[index], self.cfg, self.encoder)
        return self._houses[index]

    # ---- state for exact resume
    def state_dict(self) -> dict[str, Any]:
        def t(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x.clone()

        return {
            "house_seeds": list(self.house_seeds),
            "rng": self.rng.bit_generator.state,
            "episode": None if self.episode is None else dict(self.episode),
            "view_sum": t(self.view_sum),
            "region_sum": t(self.region_sum),
            "view_count": self.view_count,
            "region_count": self.region_count,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if list(state["house_seeds"]) != self.house_seeds:
            raise ValueError(
                f"state: saved for houses {state['house_seeds']}, this sampler has "
                f"{self.house_seeds}"
            )
        self.rng.bit_generator.state = state["rng"]
        self.episode = None if state["episode"] is None else dict(state["episode"])
        if self.episode is not None:
            self.episode["path"] = [int(p) for p in self.episode["path"]]
        self.view_sum = state["view_sum"]
        self.region_sum = state["region_sum"]
        self.view_count = int(state["view_count"])
        self.region_count = int(state["region_count"])

    # ---- sampling
    def _new_episode(self) -> None:
        h = int(self.rng.integers(len(self.house_seeds)))
        house = self.house(h)
        start = int(house.starts[int(self.rng.integers(len(house.starts)))])
        self.episode = {"house": h, "path": [start], "t": 0}

    def next_batch(self) -> Batch:
        """The next step's batch; moves the agent to a random candidate afterwards."""
        cfg = self.cfg
        for _ in range(10_000):
            if self.episode is None or self.episode["t"] >= cfg.max_episode_steps:
                self._new_episode()
            ep = self.episode
            house = self.house(ep["house"])
            node = ep["path"][-1]
            visited = set(ep["path"])
            cands = [int(j) for j in house.neighbors[node] if int(j) not in visited]
            if not cands:
                self.episode = None
                continue
            if cfg.future_views == "candidates":
                n = min(cfg.n_candidates, len(cands))
                pick = [cands[i] for i in self.rng.choice(len(cands), size=n, replace=False)]
                positions = house.nodes[pick]
            else:  # the walk moves to a candidate, the future views stand anywhere reachable
                pick = cands
                positions = self._reachable_points(house, node, cfg.n_candidates)
                if not len(positions):
                    self.episode = None
                    continue
            yaws = self.rng.uniform(0.0, 2.0 * math.pi, size=len(positions))
            batch = self._make_batch(house, ep["path"], positions, yaws)
            ep["path"].append(int(pick[int(self.rng.integers(len(pick)))]))
            ep["t"] += 1
            return batch
        raise RuntimeError("no episode with candidates found in 10000 tries")

    def _reachable_points(self, house: HouseViews, node: int, n: int) -> np.ndarray:
        """Up to ``n`` future-view positions ``[m, 3]`` for ``future_views="reachable"``:
        navigable points reachable from viewpoint ``node``, at a straight-line distance drawn
        uniformly from ``future_min_distance`` to ``future_max_distance`` in a uniform
        direction (walls between allowed), at the viewpoint's floor height."""
        cfg = self.cfg
        agent = house.nodes[node]
        grid = house.world.occupancy
        label = int(grid.component_of(agent))
        if label < 0:
            raise ValueError(f"house seed {house.seed}: viewpoint {node} is not navigable")
        kept: list[np.ndarray] = []
        for _ in range(20):
            r = self.rng.uniform(cfg.future_min_distance, cfg.future_max_distance, size=8 * n)
            a = self.rng.uniform(0.0, 2.0 * math.pi, size=8 * n)
            q = np.repeat(agent[None], 8 * n, axis=0)
            q[:, 0] += r * np.cos(a)
            q[:, 1] += r * np.sin(a)
            ok = grid.component_of(q) == label
            kept.extend(q[ok][: n - len(kept)])
            if len(kept) == n:
                break
        return np.asarray(kept, np.float64).reshape(-1, 3)

    def _make_batch(
        self, house: HouseViews, path: Sequence[int], positions: np.ndarray, yaws: np.ndarray
    ) -> Batch:
        cfg = self.cfg
        res = cfg.render_resolution
        cloud, rgb_cloud = house.path_clouds(path)
        positions = np.asarray(positions, np.float64)
        real = house.world.render_views(positions, yaws, resolution=res, ids=False)
        cam = positions.copy()
        cam[:, 2] += geometry.CAMERA_HEIGHT
        poses = geometry.camera_to_world(torch.from_numpy(cam), torch.from_numpy(yaws)).float()
        rgb = torch.from_numpy(real.rgb)
        target_views = self.encoder.image_embeddings(rgb)
        gh, gw = self.encoder.grid_size
        n_cells = gh * gw
        n_views = len(positions)
        k = min(cfg.n_regions, n_cells)
        cells = np.stack([self.rng.choice(n_cells, size=k, replace=False) for _ in range(n_views)])
        from .clip import grid_cell_boxes

        boxes = grid_cell_boxes(res, res, gh, gw)[torch.from_numpy(cells.reshape(-1))]
        view_index = torch.arange(n_views).repeat_interleave(k)
        crops = self.encoder.crop_embeddings(rgb, boxes, view_index)
        d = crops.shape[-1]
        target_regions = torch.zeros(n_views, n_cells, d)
        mask = torch.zeros(n_views, n_cells, dtype=torch.bool)
        rows = view_index
        cols = torch.from_numpy(cells.reshape(-1))
        target_regions[rows, cols] = crops
        mask[rows, cols] = True
        target_rgb = target_depth = None
        if cfg.rgbd_resolution:
            r = cfg.rgbd_resolution
            x = rgb.permute(0, 3, 1, 2).float() / 255.0
            target_rgb = F.interpolate(x, size=(r, r), mode="area").permute(0, 2, 3, 1)
            target_depth = geometry.downsize_depth(torch.from_numpy(real.depth), r, r).float()
        # running sums for the "mean training embedding" baseline of hnr-eval
        vs = F.normalize(target_views, dim=-1).sum(0)
        rs = F.normalize(crops, dim=-1).sum(0)
        self.view_sum = vs if self.view_sum is None else self.view_sum + vs
        self.region_sum = rs if self.region_sum is None else self.region_sum + rs
        self.view_count += n_views
        self.region_count += int(crops.shape[0])
        return Batch(
            cloud=cloud,
            rgb_cloud=rgb_cloud,
            poses=poses,
            target_views=target_views,
            target_regions=target_regions,
            region_mask=mask,
            target_rgb=target_rgb,
            target_depth=target_depth,
            house=house.seed,
            n_points=len(cloud),
        )
