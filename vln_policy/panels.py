"""Decision panels: one picture per decision of an episode, to see why it went wrong.

`DecisionPanels` is an ``on_decision`` callback for `vln_policy.agent.LookaheadAgent.run`.
At every decision it gathers what the policy based its choice on and what it could not see,
and writes ``<out>/episode_<id>/decision_<k>.png`` (`vln_policy.plots.decision_figure`):

- the observed 12-view panorama;
- for every candidate, the real views of its panorama (rendered from the world at the
  candidate, view 0 in the direction of travel) and beside them the predicted views: for the
  HNR variant the HNR RGB-D branch's colour render, with the cosine similarity of each
  predicted view feature to the real view's CLIP embedding (what HNR got right); for the
  ground-truth variant the real views are what the policy sees; the single-view variant sees
  only the observed view facing the candidate;
- the policy's probability of every candidate and of STOP, and the map so far.

The extra renders cost time (seconds per decision) and are made only when panels are asked
for; the agent's own run is unchanged (the callback's time is not counted in its seconds).

Example::

    panels = DecisionPanels("outputs/panels", models, "hnr_lookahead")
    agent.run([env], on_decision=panels)
    panels.written  # the PNG paths
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry
from hnr_taichi.geometry import N_VIEWS
from hnr_taichi.plots import save_figure
from vln_policy.agent import VARIANTS, DecisionTrace, NavigationModels
from vln_policy.graph import NodeKind
from vln_policy.plots import CandidateViews, decision_figure

__all__ = ["DecisionPanels"]

logger = logging.getLogger(__name__)


class DecisionPanels:
    """Writes a decision panel PNG per decision (an ``on_decision`` callback).

    Args:
        out_dir: folder of the panels (one sub-folder per episode).
        models: the agent's networks (CLIP for the real views' embeddings, HNR for its
            predicted views).
        variant: the agent's candidate representation (one of `vln_policy.agent.VARIANTS`).
        view_resolution: side of the real candidate views rendered for the panel.
        predicted_resolution: side of HNR's predicted colour views (its RGB-D branch).
        success_distance: the goal's success radius drawn on the map (m).
    """

    def __init__(
        self,
        out_dir: str | Path,
        models: NavigationModels,
        variant: str,
        view_resolution: int = 112,
        predicted_resolution: int = 24,
        success_distance: float = 3.0,
    ) -> None:
        checks.one_of("variant", variant, VARIANTS)
        view_resolution = checks.integer(
            "view_resolution", view_resolution, minimum=8, wrong_type=ValueError
        )
        predicted_resolution = checks.integer(
            "predicted_resolution", predicted_resolution, minimum=8, wrong_type=ValueError
        )
        if variant == "hnr_lookahead" and models.hnr is None:
            raise ValueError("models.hnr: panels of the 'hnr_lookahead' variant need HNR")
        self.out_dir = Path(out_dir)
        self.models = models
        self.variant = variant
        self.view_resolution = view_resolution
        self.predicted_resolution = predicted_resolution
        self.success_distance = success_distance
        self.written: list[Path] = []

    def __call__(self, trace: DecisionTrace) -> None:
        path = (
            self.out_dir
            / f"episode_{trace.env.episode.episode_id}"
            / f"decision_{trace.decision + 1:02d}.png"
        )
        views = self.candidate_views(trace)
        notes = {
            "single_view": "The policy sees each candidate as the observed view facing it.",
            "gt_lookahead": "The policy sees each candidate's real panorama (ground truth).",
            "hnr_lookahead": "The policy sees each candidate's panorama as HNR predicts it "
            "(features; the colour images come from HNR's RGB-D branch).",
        }
        fig = decision_figure(
            trace, views, self.success_distance, self.variant, note=notes[self.variant]
        )
        save_figure(fig, path)
        self.written.append(path)
        logger.info("wrote %s", path)

    # ------------------------------------------------------------------ gathering
    def candidate_views(self, trace: DecisionTrace) -> list[CandidateViews]:
        """The `CandidateViews` of a decision: real panoramas at the candidates, the
        predicted ones (HNR variant) and the policy's probabilities."""
        cand = trace.candidates
        n = len(cand.positions)
        if n == 0:
            return []
        world = trace.env.world
        pos = cand.positions.detach().cpu().numpy().astype(np.float64)
        heads = cand.headings.detach().cpu().numpy().astype(np.float64).reshape(-1)
        here = np.asarray(trace.observation.position, np.float64)
        probs = trace.probabilities
        chosen_node = trace.action - 1 if trace.action > 0 else None
        real = [
            world.render_panorama(p, float(h), resolution=self.view_resolution, ids=False).rgb
            for p, h in zip(pos, heads, strict=True)
        ]
        predicted, cosine = [None] * n, [None] * n
        if self.variant == "hnr_lookahead":
            predicted, cosine = self._hnr_views(trace, pos, heads, real)
        out = []
        for m in range(n):
            node = trace.candidate_nodes[m] if m < len(trace.candidate_nodes) else None
            d = pos[m, :2] - here[:2]
            ang = math.degrees(math.atan2(d[1], d[0]) - trace.heading)
            ang = (ang + 180.0) % 360.0 - 180.0
            note = ""
            first = trace.candidate_nodes.index(node) if node is not None else m
            if first < m:
                note = f"(the same map node as c{first})"
            elif node is not None and int(trace.node_kinds[node]) == int(NodeKind.VISITED):
                note = "(merged into a visited node)"
            elif node is not None and int(trace.node_kinds[node]) == int(NodeKind.LOOKAHEAD):
                note = "(merged into a lookahead node)"
            if self.variant == "single_view":
                note = f"policy sees observed view {int(round(ang / 30.0)) % N_VIEWS} {note}"
            out.append(
                CandidateViews(
                    label=f"c{m}",
                    probability=float(probs[node + 1]) if node is not None else math.nan,
                    distance=float(np.linalg.norm(d)),
                    angle_deg=ang,
                    real=real[m],
                    predicted=predicted[m],
                    predicted_name="HNR" if predicted[m] is not None else "",
                    cosine=cosine[m],
                    chosen=chosen_node is not None and node == chosen_node,
                    note=note.strip(),
                )
            )
        return out

    def _hnr_views(
        self, trace: DecisionTrace, pos: np.ndarray, heads: np.ndarray, real: list[np.ndarray]
    ) -> tuple[list[np.ndarray | None], list[np.ndarray | None]]:
        hnr = self.models.hnr
        n = len(pos)
        if trace.cloud is None or len(trace.cloud) == 0:
            return [None] * n, [None] * n
        p = torch.from_numpy(pos)
        h = torch.from_numpy(heads)
        with torch.no_grad():
            prepared = hnr.prepare(trace.cloud)
            poses = geometry.panorama_poses(p, h).reshape(-1, 4, 4)
            rgbd = hnr.render_rgbd(
                prepared, trace.rgb_cloud, poses, resolution=self.predicted_resolution
            )
            rgb = rgbd.rgb.float().clamp(0, 1).cpu().numpy()
            rgb = rgb.reshape(n, N_VIEWS, *rgb.shape[1:])
            views = hnr.render_panoramas(prepared, p, h).views.float().cpu()  # [n, 12, D]
            target = self.models.clip.image_embeddings(
                torch.from_numpy(np.concatenate(real))
            ).float()
            target = target.reshape(n, N_VIEWS, -1).cpu()
            cos = F.cosine_similarity(views, target, dim=-1).numpy()
        return list(rgb), list(cos)
