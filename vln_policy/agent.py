"""The navigation loop of the lookahead VLN policy (ETPNav-style map + HNR lookahead nodes).

One *decision* (a "navigation step") of `LookaheadAgent`:

1. the 12-view RGB-D panorama at the agent's pose -> CLIP view embeddings ``[12, D]`` and grid
   features ``[12, 7, 7, D]`` (lifted with depth into the episode's `FeatureCloud` when the
   HNR variant needs it, and the views' pixels into its `RGBPointCloud` for HNR's RGB-D
   branch, which renders the depth of the predicted panoramas for their lookahead nodes);
2. the waypoint predictor on the panorama's depth -> at most ``max_candidates`` candidates
   (angle, distance); candidates off the navigable floor are dropped (the controller could not
   reach them);
3. the chosen `CandidateRepresentation` (single-view, HNR lookahead, ground-truth lookahead)
   -> candidate nodes (+ lookahead nodes), all encoded by the policy's one panorama encoder;
4. `TopologicalMap` update: old lookahead nodes cleared, the agent's node becomes visited
   (feature: its encoded 12 observed views), candidates and lookahead nodes added;
5. `PolicyModel` scores -> path-branch max (or candidate scores only) -> STOP or move to the
   best candidate along the map's Dijkstra path with the low-level controller
   (`VLNEnv.move_to`).

Several episodes run in lock-step: CLIP, the waypoint predictor, the instruction encoder and
the policy are called once per decision for all active episodes.

The teacher (`teacher_targets`) picks the candidate nearest the goal by geodesic distance and
stops within ``stop_distance`` (1.5 m) of it; `LookaheadAgent.run` in training mode returns the
summed imitation loss (soft or hard target) and follows the teacher or samples from the
policy (DAgger-style, ``teacher_probability``).

Example::

    models = NavigationModels(clip=ClipEncoder(load_clip("random")), policy=PolicyModel(cfg))
    agent = LookaheadAgent(models, AgentConfig(variant="single_view", waypoint_source="occupancy"))
    result = agent.run([VLNEnv(world, episode, EnvConfig(resolution=112))])[0]
    result.metrics.sr
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry
from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud
from hnr_taichi.geometry import N_VIEWS, VIEW_STEP
from hnr_taichi.world import Action, World
from vln_policy import metrics as vm
from vln_policy.env import VLNEnv
from vln_policy.graph import NodeKind, TopologicalMap
from vln_policy.model import (
    PolicyModel,
    collate_graphs,
    graph_sample_from_map,
    instruction_chunks,
    path_branch_scores,
    stop_then_branch_log_probs,
)
from vln_policy.representations import (
    CandidateNodes,
    CandidateQuery,
    CandidateRepresentation,
    GroundTruthLookaheadRepresentation,
    HNRLookaheadRepresentation,
    RenderedPanoramas,
    SingleViewRepresentation,
)
from vln_policy.teacher import (
    hard_target_loss,
    nearest_candidate_target,
    nearest_unvisited_target,
    soft_target_loss,
    teacher_targets,
)
from vln_policy.waypoints import (
    WaypointCandidates,
    WaypointPredictor,
    occupancy_waypoints,
)

__all__ = [
    "VARIANTS",
    "AgentConfig",
    "NavigationModels",
    "StepRecord",
    "EpisodeResult",
    "DecisionTrace",
    "LookaheadAgent",
    "lift_atlas_views",
    "lift_observation",
]

logger = logging.getLogger(__name__)

VARIANTS = ("single_view", "hnr_lookahead", "gt_lookahead")
TARGETS = ("soft", "hard")
WAYPOINT_SOURCES = ("predictor", "occupancy")
STOP_AGAINST = ("candidates", "branch")


@dataclass(frozen=True)
class AgentConfig:
    """Settings of `LookaheadAgent`."""

    variant: str = "single_view"  # candidate representation: one of VARIANTS
    max_decisions: int = 15  # step budget: policy decisions per episode (then STOP)
    max_candidates: int = 5  # waypoint candidates per decision (ETPNav: 5)
    waypoint_source: str = "predictor"  # "predictor" (depth network) or "occupancy" (grid oracle)
    waypoint_threshold: float = 0.3  # heatmap threshold of candidates
    max_lookahead: int = 3  # lookahead nodes per candidate (lookahead variants)
    lookahead_threshold: float = 0.3  # heatmap threshold of lookahead waypoints
    branch_max: bool = True  # path-branch max over candidate + lookahead (False: candidates only)
    target: str = "soft"  # training target: "soft" (path-branch CE) or "hard" (nearest unvisited)
    stop_distance: float = 1.5  # the teacher stops within this geodesic distance of the goal (m)
    lookahead_depth_resolution: int = 8  # side of HNR's RGB-D depth per predicted view
    waypoint_depth_size: int = 64  # rendered depth is upsampled (bilinear) to this side
    rgb_points_per_side: int = 28  # observed views lifted to about this many RGB points a side
    gt_resolution: int = 112  # side of the real views rendered at candidates (gt_lookahead)
    hnr_samples: int | None = None  # override HNR's samples per ray at inference (None: keep)
    no_stop_decisions: int = 1  # STOP is masked for this many first decisions (start != goal)
    stop_against: str = "candidates"  # STOP vs "candidates" (own scores) or "branch" (paper)
    lookahead_max_turn_deg: float = 90.0  # lookahead nodes within this of the travel direction
    lookahead_beyond_candidate: bool = True  # ... and farther from the agent than the candidate
    teacher_stop_when_no_closer: bool = True  # teacher stops inside success_distance if no
    # candidate is nearer the goal than the agent (False: only within stop_distance)
    success_distance: float = 3.0  # the episode's success radius (m), for the teacher
    match_weight: float = 0.0  # training: weight of the instruction-map matching loss (0: off)
    candidate_keeps_current_view: bool = True  # lookahead variants: a candidate's panorama
    # is encoded with the current view facing it (False: the rendered panorama only)

    def __post_init__(self) -> None:
        checks.one_of("variant", self.variant, VARIANTS)
        checks.one_of("target", self.target, TARGETS)
        checks.one_of("waypoint_source", self.waypoint_source, WAYPOINT_SOURCES)
        shipped_predictor = (
            " (the shipped predictor, trained on 112 x 112 depth, finds no waypoint in a"
            " 16 x 16 map)"
        )
        for name, least, why in (
            ("no_stop_decisions", 0, ""),
            ("max_decisions", 1, ""),
            ("max_candidates", 1, ""),
            ("max_lookahead", 1, ""),
            ("gt_resolution", 1, ""),
            ("lookahead_depth_resolution", 1, ""),
            ("waypoint_depth_size", 32, shipped_predictor),
            ("rgb_points_per_side", 1, ""),
        ):
            v = checks.integer(
                name,
                getattr(self, name),
                minimum=least,
                what=f"an int >= {least}{why}",
                wrong_type=ValueError,
            )
            object.__setattr__(self, name, v)
        for name in ("waypoint_threshold", "lookahead_threshold", "stop_distance"):
            checks.number(name, getattr(self, name), wrong_type=ValueError)
        for name in (
            "branch_max",
            "lookahead_beyond_candidate",
            "teacher_stop_when_no_closer",
            "candidate_keeps_current_view",
        ):
            checks.flag(name, getattr(self, name))
        checks.one_of("stop_against", self.stop_against, STOP_AGAINST)
        checks.number(
            "lookahead_max_turn_deg",
            self.lookahead_max_turn_deg,
            above=0,
            maximum=180,
            what="degrees in (0, 180]",
            wrong_type=ValueError,
        )
        checks.number("success_distance", self.success_distance, above=0, wrong_type=ValueError)
        checks.number("match_weight", self.match_weight, minimum=0, wrong_type=ValueError)
        if self.hnr_samples is not None:
            hnr_samples = checks.integer(
                "hnr_samples", self.hnr_samples, what="None or an int", wrong_type=ValueError
            )
            object.__setattr__(self, "hnr_samples", hnr_samples)


@dataclass
class NavigationModels:
    """The networks an agent uses (the policy is the only one trained by `vln-train`).

    Attributes:
        clip: a `hnr_taichi.clip.ClipEncoder` (view embeddings, grid features, text tokens).
        policy: the `PolicyModel`.
        waypoints: the depth `WaypointPredictor` (None: only ``waypoint_source="occupancy"``).
        hnr: the `hnr_taichi.model.HNR` model (needed by the ``hnr_lookahead`` variant).
    """

    clip: Any
    policy: PolicyModel
    waypoints: WaypointPredictor | None = None
    hnr: Any = None


@dataclass
class StepRecord:
    """What happened at one decision (for maps and timing)."""

    position: np.ndarray  # [3] agent position at the decision
    candidates: np.ndarray  # [n_candidates, 3] this decision's candidate positions
    lookahead: np.ndarray  # [n_lookahead, 3] this decision's lookahead positions
    action: str  # "stop" or "move"
    target: np.ndarray | None  # [3] where the agent went (None for stop)
    seconds: float  # wall time of the decision (perception + policy + move), shared in a batch
    # with lookahead nodes on the map (else None): the candidate nodes on the map (branches),
    # whether the path-branch max and the candidate-only rule choose different actions at
    # this decision, and for each candidate with lookahead nodes its best lookahead node's
    # score minus its own
    branches: int | None = None
    rules_differ: bool | None = None
    lookahead_margins: list[float] | None = None

    @property
    def lookahead_leads(self) -> int | None:
        """How many branches' path-branch max is a lookahead node's score (above the
        candidate's own): the positive margins. None without lookahead nodes."""
        if self.lookahead_margins is None:
            return None
        return sum(m > 0 for m in self.lookahead_margins)


@dataclass
class EpisodeResult:
    """The outcome of one episode."""

    episode_id: str
    metrics: vm.EpisodeMetrics | vm.EpisodeFailure
    trajectory: np.ndarray  # [n_actions + 1, 3] low-level positions
    steps: list[StepRecord] = field(default_factory=list)
    n_actions: int = 0  # low-level actions taken
    seconds: float = 0.0  # wall time of the episode
    cloud: FeatureCloud | None = None  # the episode's feature cloud (HNR variant, or keep_cloud)

    @property
    def seconds_per_step(self) -> float:
        """Mean wall time per navigation decision."""
        return self.seconds / max(1, len(self.steps))


@dataclass
class DecisionTrace:
    """One decision of one episode as `LookaheadAgent.run`'s ``on_decision`` callback sees it:
    what the agent observed, its candidates, its map and the policy's scores, before it moves.
    Built only when a callback is given (diagnostic pictures); the clouds are the live ones,
    valid during the call.
    """

    episode_index: int  # index of the episode's env in run()'s envs
    decision: int  # 0-based decision number
    max_decisions: int  # the episode's decision budget
    env: VLNEnv  # world, episode and the trajectory so far
    observation: Any  # the env's Observation at the decision (rgb [12, H, W, 3], depth, pose)
    heading: float  # heading the candidate angles are relative to (radians)
    candidates: CandidateNodes  # this decision's candidate and lookahead nodes
    candidate_nodes: list[int]  # map node of each candidate (row of candidates.positions)
    node_positions: np.ndarray  # [n_nodes, 3] the topological map's nodes
    node_kinds: np.ndarray  # [n_nodes] NodeKind values
    current_node: int  # the agent's map node
    scores: np.ndarray  # [1 + n_nodes] action scores: column 0 STOP, node n at n + 1; -inf masked
    action: int = -1  # the chosen column (0 STOP, else node + 1)
    steps: list[StepRecord] = field(default_factory=list)  # the earlier decisions
    cloud: FeatureCloud | None = None  # the feature cloud, this decision's panorama lifted
    rgb_cloud: RGBPointCloud | None = None  # the observed RGB points (HNR variant)

    @property
    def probabilities(self) -> np.ndarray:
        """``[1 + n_nodes]`` softmax of the finite scores (0 where masked)."""
        s = np.asarray(self.scores, np.float64)
        ok = np.isfinite(s)
        p = np.zeros_like(s)
        if ok.any():
            e = np.exp(s[ok] - s[ok].max())
            p[ok] = e / e.sum()
        return p


def lift_atlas_views(
    cloud: FeatureCloud, rgb_cloud: RGBPointCloud | None, views: Any, step: int
) -> None:
    """`lift_observation` for a panorama read from a feature atlas (`AtlasViews`): its grid
    features lifted with the stored region depth, its stored RGB points (the same cloud as a
    live render-and-encode at the snapped pose)."""
    if views.grid is None or views.depth is None:
        raise ValueError("atlas: the HNR variant needs the stores 'grid' and 'depth'")
    cloud.add_views(views.grid, views.depth, views.poses, step=step)
    if rgb_cloud is not None:
        if views.rgb_points is None:
            raise ValueError("atlas: the HNR variant needs the store 'rgb_points'")
        rgb_cloud.append(
            RGBPointCloud.from_views(
                views.rgb_points.numpy(), views.rgb_points_depth.numpy(), views.poses, stride=1
            )
        )


def lift_observation(
    cloud: FeatureCloud,
    rgb_cloud: RGBPointCloud | None,
    grid: torch.Tensor,
    rgb: np.ndarray,
    depth: np.ndarray,
    position: np.ndarray,
    heading: float,
    step: int,
    rgb_points_per_side: int = 28,
) -> None:
    """Add one observed panorama to an episode's clouds, in place: its CLIP grid features
    ``[12, h, w, D]`` lifted with ``depth [12, H, W]`` into ``cloud``, and (when given) every
    ``H // rgb_points_per_side``-th pixel of ``rgb [12, H, W, 3]`` into ``rgb_cloud`` (the
    density of HNR's pre-training: 28 x 28 points per view)."""
    poses = geometry.panorama_poses(
        torch.as_tensor(np.asarray(position, np.float64))[None],
        torch.tensor([heading], dtype=torch.float64),
    )[0]
    cloud.add_views(grid, torch.from_numpy(np.asarray(depth)), poses, step=step)
    if rgb_cloud is not None:
        stride = max(1, depth.shape[-1] // rgb_points_per_side)
        rgb_cloud.append(RGBPointCloud.from_views(rgb, depth, poses, stride=stride))


# ----------------------------------------------------------------------------- agent


@dataclass
class _Episode:
    env: VLNEnv
    index: int
    tmap: TopologicalMap
    goal_field: np.ndarray
    cloud: FeatureCloud | None
    start_time: float
    rgb_cloud: RGBPointCloud | None = None  # observed RGB points (HNR's RGB-D branch)
    steps: list[StepRecord] = field(default_factory=list)
    done: bool = False
    result: EpisodeResult | None = None


@dataclass
class _Decision:
    """What `LookaheadAgent._decide` returns for its active episodes (rows)."""

    scores: torch.Tensor  # [n, 1 + n_nodes] detached action scores (STOP column 0)
    actions: torch.Tensor  # [n] the policy's greedy actions (column of scores)
    maps: list[TopologicalMap]  # each episode's map after this decision's update
    records: list[StepRecord]  # each episode's record of this decision
    traces: list[DecisionTrace] = field(default_factory=list)  # when traced
    loss: torch.Tensor | None = None  # training: the loss summed over the episodes
    teacher: torch.Tensor | None = None  # training: [n] the teacher's actions
    match_loss: float | None = None  # training: the matching loss, when it applies


class LookaheadAgent:
    """Runs episodes with a `PolicyModel` and one candidate representation.

    Args:
        models: the networks (`NavigationModels`).
        config: agent settings (`AgentConfig`).
        keep_cloud: build and return the feature cloud also for variants that do not need it
            (for the navigation command's picture).
    """

    def __init__(
        self, models: NavigationModels, config: AgentConfig | None = None, keep_cloud: bool = False
    ) -> None:
        if not isinstance(models, NavigationModels):
            raise TypeError(f"models: expected NavigationModels, got {type(models).__name__}")
        config = AgentConfig() if config is None else config
        if not isinstance(config, AgentConfig):
            raise TypeError(f"config: expected AgentConfig, got {type(config).__name__}")
        if config.variant == "hnr_lookahead" and models.hnr is None:
            raise ValueError("models.hnr: the 'hnr_lookahead' variant needs an HNR model, got None")
        if config.waypoint_source == "predictor" and models.waypoints is None:
            raise ValueError(
                "models.waypoints: waypoint_source='predictor' needs a WaypointPredictor, got "
                "None (use waypoint_source='occupancy' for the occupancy-grid oracle)"
            )
        self.models = models
        self.config = config
        self.keep_cloud = keep_cloud
        self.match_losses: list[float] = []
        self._chunks: tuple[torch.Tensor, torch.Tensor] | None = None  # this run's chunks
        if models.hnr is not None and config.hnr_samples is not None:
            import dataclasses

            models.hnr.cfg = dataclasses.replace(models.hnr.cfg, n_samples=config.hnr_samples)

    # ------------------------------------------------------------------ perception helpers
    def _waypoints(self, world: World, depth: torch.Tensor, positions, headings, k, thr):
        """Waypoints of panoramas ``depth [n, 12, H, W]`` at ``positions`` / ``headings``."""
        if self.config.waypoint_source == "occupancy":
            return occupancy_waypoints(world, positions, headings, k, thr)
        return self.models.waypoints.predict(depth, max_candidates=k, threshold=thr)

    def _representation(self, ep: _Episode) -> CandidateRepresentation:
        cfg = self.config
        if cfg.variant == "single_view":
            return SingleViewRepresentation()
        world = ep.env.world
        last: dict[str, Any] = {}

        forward_only = cfg.lookahead_max_turn_deg < 180 or cfg.lookahead_beyond_candidate
        n_considered = max(cfg.max_lookahead, cfg.max_candidates) if forward_only else None
        look_kw = {
            "threshold": cfg.lookahead_threshold,
            "max_lookahead": cfg.max_lookahead,
            "max_turn": math.radians(cfg.lookahead_max_turn_deg),
            "beyond_candidate": cfg.lookahead_beyond_candidate,
            "keep_current_view": cfg.candidate_keeps_current_view,
        }

        def lookahead_waypoints(depth: torch.Tensor) -> WaypointCandidates:
            return self._waypoints(
                world,
                depth,
                last["positions"],
                last["headings"],
                cfg.max_lookahead if n_considered is None else n_considered,
                cfg.lookahead_threshold,
            )

        if cfg.variant == "hnr_lookahead":
            hnr = self.models.hnr
            prepared = hnr.prepare(ep.cloud)

            def render(positions: torch.Tensor, headings: torch.Tensor) -> RenderedPanoramas:
                last["positions"] = positions.detach().cpu().numpy()
                last["headings"] = headings.detach().cpu().numpy()
                # the occupancy oracle places lookahead nodes without depth: no RGB-D render
                occupancy = cfg.waypoint_source == "occupancy"
                with torch.no_grad():
                    out = hnr.render_panoramas(
                        prepared,
                        positions,
                        headings,
                        depth_resolution=None if occupancy else cfg.lookahead_depth_resolution,
                        rgb_cloud=ep.rgb_cloud,
                    )
                s = cfg.waypoint_depth_size
                depth = F.interpolate(
                    out.depth.float(), size=(s, s), mode="bilinear", align_corners=False
                )
                return RenderedPanoramas(out.views.float(), depth)

            return HNRLookaheadRepresentation(render, lookahead_waypoints, **look_kw)

        clip = self.models.clip

        atlas = ep.env.atlas

        def render_gt(positions: torch.Tensor, headings: torch.Tensor) -> RenderedPanoramas:
            pos = positions.detach().cpu().numpy().astype(np.float64)
            hd = headings.detach().cpu().numpy().astype(np.float64)
            last["positions"], last["headings"] = pos, hd
            if atlas is not None:  # training on the atlas: the snapped panoramas
                snap = atlas.snap(pos.reshape(-1, 3), hd.reshape(-1))
                panos = [
                    atlas.panorama(int(i), int(h))
                    for i, h in zip(snap.index, snap.heading_index, strict=True)
                ]
                if panos[0].view_depth is None or panos[0].embedding is None:
                    raise ValueError(
                        "atlas: ground-truth lookahead needs the stores 'embedding' and "
                        "'view_depth'"
                    )
                views = torch.stack([v.embedding for v in panos]).float()
                return RenderedPanoramas(views, torch.stack([v.view_depth for v in panos]))
            rgb, depth = [], []
            for p, h in zip(pos, hd, strict=True):
                r = world.render_panorama(p, float(h), resolution=cfg.gt_resolution, ids=False)
                rgb.append(r.rgb)
                depth.append(r.depth)
            emb = clip.image_embeddings(torch.from_numpy(np.concatenate(rgb)))
            views = emb.reshape(len(pos), N_VIEWS, -1).float()
            return RenderedPanoramas(views, torch.from_numpy(np.stack(depth)).float())

        return GroundTruthLookaheadRepresentation(render_gt, lookahead_waypoints, **look_kw)

    def _goal_distance(self, ep: _Episode, points: np.ndarray) -> np.ndarray:
        grid = ep.env.world.occupancy
        ij = grid.cell_of(np.asarray(points, float).reshape(-1, 3))
        nx, ny = grid.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] >= 0) & (ij[:, 1] < ny)
        ijc = np.clip(ij, 0, [nx - 1, ny - 1])
        d = ep.goal_field[ijc[:, 0], ijc[:, 1]].astype(np.float64)
        return np.where(inside, d, np.inf)

    def _perceive(
        self, obs: list[Any], device: Any
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """View embeddings ``[n, 12, D]``, grid features ``[n, 12, gh, gw, D]`` (None when an
        atlas does not store them) and depth ``[n, 12, H, W]`` (None when an atlas does not
        store it) of the observations: CLIP on the rendered views, or the atlas's views."""
        n = len(obs)
        from_atlas = [o.views is not None for o in obs]
        if any(from_atlas) and not all(from_atlas):
            raise ValueError("envs: expected all environments with an atlas or none, got a mix")
        if not from_atlas[0]:
            rgb = torch.from_numpy(np.concatenate([o.rgb for o in obs]))
            depth = torch.from_numpy(np.stack([o.depth for o in obs])).float()
            vf = self.models.clip.encode_views(rgb)
            emb = vf.embedding.reshape(n, N_VIEWS, -1).to(device)
            grid = vf.grid.reshape(n, N_VIEWS, *vf.grid.shape[1:])
            return emb, grid, depth
        views = [o.views for o in obs]
        if views[0].embedding is None:
            raise ValueError("atlas: expected the store 'embedding' (view features), it has none")
        emb = torch.stack([v.embedding for v in views]).to(device)
        grid = None if views[0].grid is None else torch.stack([v.grid for v in views])
        depth = None
        if obs[0].depth is not None:
            depth = torch.from_numpy(np.stack([o.depth for o in obs])).float()
        if depth is None and self.config.waypoint_source == "predictor":
            raise ValueError(
                "atlas: waypoint_source='predictor' needs the store 'view_depth' (the "
                "predictor's input), the atlas has none"
            )
        return emb, grid, depth

    # ------------------------------------------------------------------ the loop
    def run(
        self,
        envs: Sequence[VLNEnv],
        *,
        train: bool = False,
        teacher_probability: float = 1.0,
        generator: torch.Generator | None = None,
        progress: Callable[[int, int], None] | None = None,
        on_decision: Callable[[DecisionTrace], None] | None = None,
    ) -> list[EpisodeResult] | tuple[list[EpisodeResult], torch.Tensor, int]:
        """Run one episode per environment, in lock-step.

        Args:
            envs: fresh or used `VLNEnv`s (each is reset here).
            train: imitation mode: compute the teacher's targets and the loss (autograd on),
                follow the teacher with probability ``teacher_probability`` per decision,
                otherwise sample the policy's action (DAgger-style).
            teacher_probability: see ``train``.
            generator: torch generator for the sampling (seeded by the caller).
            progress: ``progress(decision, n_active)`` called after every decision.
            on_decision: ``on_decision(trace)`` called for every episode at every decision,
                with its `DecisionTrace`, after the policy chose and before the agent moves
                (None: no trace is built). Its time is not counted in the episode's seconds.

        Returns:
            Eval: one `EpisodeResult` per env. Train: ``(results, loss_sum, n_terms)`` with
            the summed loss over all decisions of all episodes (divide by ``n_terms``).
        """
        if len(envs) == 0:
            raise ValueError("envs: expected at least one VLNEnv, got none")
        for k, env in enumerate(envs):
            if not isinstance(env, VLNEnv):
                raise TypeError(f"envs[{k}]: expected a VLNEnv, got {type(env).__name__}")
        if not 0.0 <= teacher_probability <= 1.0:
            raise ValueError(
                f"teacher_probability: expected a value in [0, 1], got {teacher_probability!r}"
            )
        cfg = self.config
        models = self.models
        policy = models.policy
        device = next(policy.parameters()).device
        need_cloud = cfg.variant == "hnr_lookahead" or self.keep_cloud
        dim = int(models.clip.embed_dim)
        episodes: list[_Episode] = []
        for k, env in enumerate(envs):
            env.reset()
            field_ = env.world.occupancy.distance_field(env.episode.goal_position)
            cloud = FeatureCloud.empty(dim) if need_cloud else None
            episodes.append(
                _Episode(
                    env,
                    k,
                    TopologicalMap(),
                    field_,
                    cloud,
                    time.perf_counter(),
                    rgb_cloud=RGBPointCloud.empty() if cfg.variant == "hnr_lookahead" else None,
                )
            )

        grad = torch.enable_grad() if train else torch.no_grad()
        loss_sum = torch.zeros((), device=device)
        n_terms = 0
        self.match_losses: list[float] = []  # this run's matching losses (training, per decision)
        with grad:
            texts = [e.env.episode.instruction_text for e in episodes]
            tf = models.clip.text_token_features(texts)
            max_tokens = policy.config.max_instruction_tokens
            feats, tmask = tf.features.to(device), tf.mask.to(device)
            if feats.shape[1] > max_tokens:
                logger.warning("instructions cut to %d tokens", max_tokens)
                feats, tmask = feats[:, :max_tokens], tmask[:, :max_tokens]
            words_all = policy.encode_instruction(feats, tmask)
            self._chunks = self._instruction_chunks(texts, device)
            for decision in range(cfg.max_decisions):
                active = [e for e in episodes if not e.done]
                if not active:
                    break
                t0 = time.perf_counter()
                out = self._decide(
                    active, words_all, tmask, train, decision, trace=on_decision is not None
                )
                if train:
                    loss_sum = loss_sum + out.loss
                    n_terms += len(active)
                    if out.match_loss is not None:
                        self.match_losses.append(out.match_loss)
                actions = out.actions
                if train:
                    use_teacher = torch.rand(len(active), generator=generator) < teacher_probability
                    probs = torch.softmax(out.scores.float(), dim=1)
                    sampled = torch.multinomial(probs, 1, generator=generator).squeeze(1)
                    actions = torch.where(use_teacher, out.teacher, sampled.to(actions.device))
                seconds = (time.perf_counter() - t0) / len(active)
                if on_decision is not None:
                    t_cb = time.perf_counter()
                    for j, tr in enumerate(out.traces):
                        tr.action = int(actions[j])
                        on_decision(tr)
                    for ep in active:  # the callback's time is not the episode's
                        ep.start_time += time.perf_counter() - t_cb
                for j, ep in enumerate(active):
                    self._act(ep, int(actions[j]), out.maps[j], out.records[j], seconds)
                    if ep.done:
                        self._finish(ep)
                if progress is not None:
                    progress(decision + 1, sum(not e.done for e in episodes))
            for ep in episodes:
                if not ep.done:  # step budget spent: stop where the agent is
                    if not ep.env.done:
                        ep.env.step(Action.STOP)
                    ep.done = True
                    self._finish(ep)
        results = [e.result for e in episodes]
        if train:
            return results, loss_sum, n_terms
        return results

    def _decide(
        self,
        active: list[_Episode],
        words_all: torch.Tensor,
        tmask: torch.Tensor,
        train: bool,
        decision: int,
        trace: bool = False,
    ) -> _Decision:
        """One decision of every active episode: perceive, build the candidates and the map,
        score (and, training, the teacher's action and the loss)."""
        policy = self.models.policy
        device = next(policy.parameters()).device
        obs = [e.env.observe() for e in active]
        emb, grid, depth = self._perceive(obs, device)
        positions = np.stack([o.position for o in obs])
        # on an atlas the views look from the snapped heading: candidate angles are relative
        # to it (the position error, about 0.2 m, is left: nodes stay where the agent is)
        headings = np.array([o.heading if o.snap is None else float(o.snap.heading) for o in obs])
        wps = self._candidate_waypoints(active, depth, positions, headings)
        # the visited nodes' features: the 12 observed views
        n = len(active)
        angles = (torch.arange(N_VIEWS, device=device).float() * VIEW_STEP)[None].expand(n, -1)
        vmask = torch.ones(n, N_VIEWS, dtype=torch.bool, device=device)
        visited_feat = self._encoder()(emb, vmask, angles)
        samples, records, pending = [], [], []
        for j, ep in enumerate(active):
            self._lift(ep, obs[j], None if grid is None else grid[j], headings[j], decision)
            nodes, cand_ids = self._update_map(
                ep, wps[j], positions[j], float(headings[j]), emb[j], visited_feat[j]
            )
            records.append(
                StepRecord(
                    positions[j].copy(),
                    nodes.positions.detach().cpu().numpy().astype(np.float64),
                    nodes.lookahead_positions.detach().cpu().numpy().astype(np.float64),
                    "",
                    None,
                    0.0,
                )
            )
            samples.append(graph_sample_from_map(ep.tmap, positions[j], float(headings[j])))
            if trace:
                pending.append((obs[j], float(headings[j]), nodes, list(cand_ids)))
        batch = collate_graphs([s._replace(features=s.features.to(device)) for s in samples])
        idx = torch.tensor([e.index for e in active], device=device)
        out = policy(words_all[idx], tmask[idx], batch, *self._instruction_index(idx))
        scores, act_scores = self._action_scores(out, batch, decision)
        result = _Decision(act_scores, act_scores.argmax(dim=1), [e.tmap for e in active], records)
        if not train:
            self._compare_rules(out, batch, decision, act_scores, records)
        if trace:
            result.traces = [
                self._trace(ep, decision, *pending[j], act_scores[j]) for j, ep in enumerate(active)
            ]
        if train:
            self._imitation(result, active, positions, batch, out, scores, words_all, tmask, idx)
        return result

    def _instruction_chunks(
        self, texts: list[str], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """``(chunks [n, max_chunks, D], mask [n, max_chunks])``: the unit CLIP text
        embeddings of each instruction's chunks (`instruction_chunks`), for a policy with
        ``text_similarity``; None for one without."""
        c = self.models.policy.config
        if not c.text_similarity:
            return None
        pieces = [instruction_chunks(t, c.max_chunks) for t in texts]
        flat = [p for ps in pieces for p in ps]
        emb = self.models.clip.text_embeddings(flat, normalize=True).float().to(device)
        chunks = torch.zeros(len(texts), c.max_chunks, emb.shape[-1], device=device)
        mask = torch.zeros(len(texts), c.max_chunks, dtype=torch.bool, device=device)
        k = 0
        for i, ps in enumerate(pieces):
            chunks[i, : len(ps)] = emb[k : k + len(ps)]
            mask[i, : len(ps)] = True
            k += len(ps)
        return chunks, mask

    def _instruction_index(self, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The policy's ``instruction_index`` argument for the rollout's episodes ``idx``
        (nothing without text similarity)."""
        return () if self._chunks is None else (idx,)

    def _encoder(self) -> Any:
        """The policy's view-set encoder, given this rollout's instruction chunks when it
        compares the views with them."""
        encode = self.models.policy.encode_views
        if self._chunks is None:
            return encode
        return functools.partial(encode, chunks=self._chunks[0], chunk_mask=self._chunks[1])

    def _candidate_waypoints(
        self,
        active: list[_Episode],
        depth: torch.Tensor | None,
        positions: np.ndarray,
        headings: np.ndarray,
    ) -> list[WaypointCandidates]:
        """Each episode's waypoints: the predictor batched over episodes, or the occupancy
        oracle per world."""
        cfg = self.config
        if cfg.waypoint_source == "predictor":
            wp = self.models.waypoints.predict(
                depth, max_candidates=cfg.max_candidates, threshold=cfg.waypoint_threshold
            )
            return [WaypointCandidates(*(t[j : j + 1] for t in wp)) for j in range(len(active))]
        return [
            occupancy_waypoints(
                e.env.world,
                positions[j : j + 1],
                headings[j : j + 1],
                cfg.max_candidates,
                cfg.waypoint_threshold,
            )
            for j, e in enumerate(active)
        ]

    def _lift(
        self, ep: _Episode, obs: Any, grid: torch.Tensor | None, heading: float, decision: int
    ) -> None:
        """Add the observation to the episode's clouds (the HNR variant, or keep_cloud)."""
        if ep.cloud is None:
            return
        if obs.views is not None:
            lift_atlas_views(ep.cloud, ep.rgb_cloud, obs.views, decision)
            return
        lift_observation(
            ep.cloud,
            ep.rgb_cloud,
            grid,
            obs.rgb,
            obs.depth,
            obs.position,
            float(heading),
            decision,
            self.config.rgb_points_per_side,
        )

    def _update_map(
        self,
        ep: _Episode,
        wp: WaypointCandidates,
        position: np.ndarray,
        heading: float,
        views: torch.Tensor,
        visited_feature: torch.Tensor,
    ) -> tuple[CandidateNodes, list[int]]:
        """The representation's candidate (and lookahead) nodes of the waypoints that land on
        the navigable floor, added to the episode's map where the agent now is; returns the
        nodes and the map node of each candidate."""
        keep = wp.mask[0]
        a = wp.angles[0][keep].float()
        r = wp.distances[0][keep].float()
        cand_xy = position[None, :2] + r.numpy()[:, None] * np.stack(
            [np.cos(heading + a.numpy()), np.sin(heading + a.numpy())], -1
        )
        ok = torch.from_numpy(ep.env.world.is_navigable(cand_xy.reshape(-1, 2)))
        if not bool(ok.all()):
            logger.debug("dropped %d off-floor candidates", int((~ok).sum()))
        a, r = a[ok], r[ok]
        query = CandidateQuery(torch.as_tensor(position, dtype=torch.float32), heading, views, a, r)
        nodes: CandidateNodes = self._representation(ep)(query, self._encoder())
        tmap = ep.tmap
        tmap.clear_lookahead()
        tmap.arrive(position, feature=visited_feature, target=None)
        cand_ids = tmap.add_candidates(
            nodes.positions.detach().cpu().numpy().astype(np.float64),
            list(nodes.features),
            parent=tmap.current,
        )
        look_pos = nodes.lookahead_positions.detach().cpu().numpy().astype(np.float64)
        for m, cid in enumerate(cand_ids):
            sel = (nodes.lookahead_parent == m).nonzero().flatten().tolist()
            if sel and tmap.kind(cid) == NodeKind.CANDIDATE:
                tmap.add_lookahead(cid, look_pos[sel], [nodes.lookahead_features[i] for i in sel])
        return nodes, cand_ids

    def _compare_rules(
        self,
        out: Any,
        batch: Any,
        decision: int,
        act_scores: torch.Tensor,
        records: list[StepRecord],
    ) -> None:
        """Fill each record's ``branches``, ``rules_differ`` and ``lookahead_margins`` (maps
        with lookahead nodes only): the measurement behind the candidate-only ablation, taken at
        every evaluated decision whichever rule acts."""
        kinds, mask = batch.kinds.long(), batch.mask.bool()
        has_look = ((kinds == int(NodeKind.LOOKAHEAD)) & mask).any(dim=1)
        if not bool(has_look.any()):
            return
        is_cand = (kinds == int(NodeKind.CANDIDATE)) & mask
        node = out.logits[:, 1:].detach()
        # each branch's best lookahead score: the path-branch max of the lookahead nodes alone
        look_only = path_branch_scores(
            torch.where(kinds == int(NodeKind.LOOKAHEAD), node, torch.full_like(node, -math.inf)),
            kinds,
            batch.parent,
            mask,
        )
        has_branch = is_cand & torch.isfinite(look_only)
        margins = look_only - node
        _, other = self._action_scores(out, batch, decision, branch_max=not self.config.branch_max)
        differ = act_scores.argmax(dim=1) != other.argmax(dim=1)
        for j, rec in enumerate(records):
            if bool(has_look[j]):
                rec.branches = int(is_cand[j].sum())
                rec.rules_differ = bool(differ[j])
                rec.lookahead_margins = margins[j][has_branch[j]].float().tolist()

    def _action_scores(
        self, out: Any, batch: Any, decision: int, branch_max: bool | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(scores, act_scores)``: the differentiable action scores of the configured rule
        (STOP against the candidates, the paper's path-branch max, or candidates only;
        ``branch_max`` overrides the configuration's choice) and their detached copy with
        STOP masked in the first ``no_stop_decisions`` decisions."""
        cfg = self.config
        branch_max = cfg.branch_max if branch_max is None else branch_max
        if branch_max and cfg.stop_against == "candidates":
            scores = stop_then_branch_log_probs(
                out.logits, out.branch_logits, batch.kinds, batch.mask
            )
        elif branch_max:
            scores = out.branch_logits
        else:
            is_cand = (batch.kinds == int(NodeKind.CANDIDATE)) & batch.mask
            node = out.logits[:, 1:].masked_fill(~is_cand, -math.inf)
            scores = torch.cat([out.logits[:, :1], node], dim=1)
        act_scores = scores.detach()
        if decision < cfg.no_stop_decisions:
            # no STOP yet, unless there is nowhere to go
            can_move = torch.isfinite(act_scores[:, 1:]).any(dim=1)
            act_scores = act_scores.clone()
            act_scores[can_move, 0] = -math.inf
        return scores, act_scores

    def _imitation(
        self,
        result: _Decision,
        active: list[_Episode],
        positions: np.ndarray,
        batch: Any,
        out: Any,
        scores: torch.Tensor,
        words_all: torch.Tensor,
        tmask: torch.Tensor,
        idx: torch.Tensor,
    ) -> None:
        """The teacher's actions and the decision's loss (summed over its episodes) into
        ``result``."""
        cfg = self.config
        device = scores.device
        n = batch.mask.shape[1]
        goal_d = [torch.as_tensor(self._goal_distance(ep, ep.tmap.positions)) for ep in active]
        gd = torch.stack(
            [F.pad(g.float(), (0, n - g.shape[0]), value=math.inf) for g in goal_d]
        ).to(device)
        gd = torch.nan_to_num(gd, nan=math.inf)
        ad = torch.tensor(
            [float(self._goal_distance(ep, positions[j][None])[0]) for j, ep in enumerate(active)],
            device=device,
        )
        teacher, stop = teacher_targets(
            gd,
            batch.kinds,
            batch.mask,
            ad,
            cfg.stop_distance,
            cfg.success_distance if cfg.teacher_stop_when_no_closer else None,
        )
        if cfg.target == "soft":
            target = nearest_candidate_target(gd, batch.kinds, batch.mask, stop=stop)
            loss = soft_target_loss(scores, target) * len(active)
        else:
            hard = nearest_unvisited_target(gd, batch.kinds, batch.mask, stop=stop)
            loss = hard_target_loss(out.logits, hard) * len(active)
        if cfg.match_weight > 0:
            match = self._match_loss(active, words_all, tmask, batch, out, idx)
            if match is not None:
                loss = loss + cfg.match_weight * match * len(active)
                result.match_loss = float(match.detach())
        result.loss = loss
        result.teacher = teacher

    def _trace(
        self,
        ep: _Episode,
        decision: int,
        observation: Any,
        heading: float,
        nodes: CandidateNodes,
        cand_ids: list[int],
        scores: torch.Tensor,
    ) -> DecisionTrace:
        tmap = ep.tmap
        n = tmap.n_nodes
        return DecisionTrace(
            episode_index=ep.index,
            decision=decision,
            max_decisions=self.config.max_decisions,
            env=ep.env,
            observation=observation,
            heading=heading,
            candidates=nodes,
            candidate_nodes=cand_ids,
            node_positions=np.asarray(tmap.positions, np.float64).copy(),
            node_kinds=np.asarray(tmap.kinds).copy(),
            current_node=int(tmap.current),
            scores=scores[: n + 1].detach().float().cpu().numpy(),
            steps=list(ep.steps),
            cloud=ep.cloud,
            rgb_cloud=ep.rgb_cloud,
        )

    def _match_loss(
        self,
        active: list[_Episode],
        words_all: torch.Tensor,
        tmask: torch.Tensor,
        batch: Any,
        out: Any,
        idx: torch.Tensor,
    ) -> torch.Tensor | None:
        """Instruction-map matching (the auxiliary loss that makes the encoder read the
        words): each map with its own instruction is a positive, the same map with the
        instruction of another episode of the batch (another path: never a paraphrase of its
        own) a negative; binary cross-entropy of `PolicyModel.instruction_match`. None when
        the batch has no such pair."""
        policy = self.models.policy
        n = len(active)
        paths = [(e.env.episode.scene_id, e.env.episode.trajectory_id) for e in active]
        other: list[int | None] = []
        for j in range(n):  # the next episode of the batch on another path
            later = [(j + s) % n for s in range(1, n)]
            other.append(next((k for k in later if paths[k] != paths[j]), None))
        keep = [j for j in range(n) if other[j] is not None]
        if not keep:
            return None
        rows = torch.tensor(keep, device=idx.device)
        neg_idx = idx[torch.tensor([other[j] for j in keep], device=idx.device)]
        sub = type(batch)(*(t[rows] for t in batch))
        neg = policy(words_all[neg_idx], tmask[neg_idx], sub, *self._instruction_index(neg_idx))
        pos_logit = policy.instruction_match(out.states[rows])
        neg_logit = policy.instruction_match(neg.states)
        logits = torch.cat([pos_logit, neg_logit])
        labels = torch.cat([torch.ones_like(pos_logit), torch.zeros_like(neg_logit)])
        return F.binary_cross_entropy_with_logits(logits, labels)

    def _act(
        self, ep: _Episode, action: int, tmap: TopologicalMap, record: StepRecord, seconds: float
    ) -> None:
        env = ep.env
        record.seconds = seconds
        ep.steps.append(record)
        if action == 0 or action - 1 >= tmap.n_nodes:
            record.action = "stop"
            if not env.done:
                env.step(Action.STOP)
            ep.done = True
            return
        node = action - 1
        record.action = "move"
        record.target = tmap.position(node)
        path = tmap.path_from_current(node) or [node]
        t0 = time.perf_counter()
        for n in path[1:] if len(path) > 1 else path:
            try:
                env.move_to(tmap.position(n))
            except ValueError as exc:
                logger.warning(
                    "episode %s: cannot reach node %d: %s", env.episode.episode_id, n, exc
                )
                break
            if env.done:
                break
        record.seconds += time.perf_counter() - t0
        if env.done:
            ep.done = True

    def _finish(self, ep: _Episode) -> None:
        env = ep.env
        metrics = env.metrics()
        ep.result = EpisodeResult(
            env.episode.episode_id,
            metrics,
            env.trajectory_array(),
            ep.steps,
            len(env.actions),
            time.perf_counter() - ep.start_time,
            ep.cloud,
        )
