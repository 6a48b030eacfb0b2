"""Pictures of navigation, drawn with matplotlib in the style of `hnr_taichi.plots`.

- `episode_map_figure`: the top-down map of an episode: start, goal and its success radius,
  the reference path, the agent's path, every decision's position (numbered), candidates and
  lookahead nodes, with a legend, room and furniture labels placed without overlap, the
  instruction and the metrics printed on the figure; `draw_map` saves it as a PNG.
- `draw_cloud`: a saved feature cloud with the agent's path, rendered offscreen with open3d
  (in a child process) to a PNG: ``vln-navigate``'s cloud picture.
- `decision_figure`: one decision (`vln_policy.agent.DecisionTrace`): the observed panorama,
  each candidate's real and predicted views side by side with the policy's probability, and
  the map so far: what to open to see why an episode failed (`vln_policy.panels` gathers the
  views, ``vln-navigate --panels DIR`` writes one per decision).
- `navigation_results_figure`: ``vln-eval``'s results: SR, SPL and nDTW of every
  configuration with their 95 % bootstrap intervals, and the paired differences.

The ``*_figure`` functions return a `matplotlib.figure.Figure` (Agg canvas, no pyplot); save
it with `hnr_taichi.plots.save_figure`. The ``draw_*`` functions write a PNG and return its
path.
"""

from __future__ import annotations

import math
import sys
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hnr_taichi.geometry import N_VIEWS
from hnr_taichi.plots import (
    COLOURS,
    MAP_COLOURS,
    LabelRequest,
    draw_world_map,
    interval_row,
    legend_line,
    legend_marker,
    map_axes_size,
    new_figure,
    place_labels,
    plot_style,
    save_figure,
)

__all__ = [
    "CandidateViews",
    "decision_figure",
    "draw_cloud",
    "draw_map",
    "episode_map_figure",
    "navigation_results_figure",
]


# ----------------------------------------------------------------------------- the map


def _xy(points: Any) -> np.ndarray:
    return np.asarray(points, float).reshape(-1, np.asarray(points).shape[-1])[:, :2]


def _draw_navigation(
    ax: Any,
    world: Any,
    episode: Any,
    trajectory: Any,
    steps: Sequence[Any],
    success_distance: float,
    trace: Any = None,
) -> tuple[list[Any], list[LabelRequest], list[np.ndarray]]:
    """The world map, the episode and the agent's decisions on ``ax``; returns the legend
    handles, the label requests and the points labels must keep clear of."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    labels = draw_world_map(ax, world)
    avoid: list[np.ndarray] = []
    handles: list[Any] = []
    c = MAP_COLOURS
    ref = episode.reference_path_array
    if len(ref) > 1:
        r = _xy(ref)
        (h,) = ax.plot(
            r[:, 0], r[:, 1], ls="--", lw=1.6, color=c["reference"], marker=".", ms=5, zorder=4
        )
        h.set_label("reference path")
        handles.append(h)
        avoid.append(r)
    traj = _xy(trajectory) if len(trajectory) else np.zeros((0, 2))
    if len(traj) > 1:
        tl = float(np.linalg.norm(np.diff(traj, axis=0), axis=1).sum())
        (h,) = ax.plot(traj[:, 0], traj[:, 1], color=c["agent"], lw=2.0, zorder=5)
        h.set_label(f"agent path ({tl:.1f} m)")
        handles.append(h)
    start = _xy(episode.start_position_array)[0]
    goal = _xy(episode.goal_position)[0]
    ax.add_patch(
        Circle(goal, success_distance, fill=False, ec=c["goal"], ls="--", lw=1.4, zorder=6)
    )
    ax.add_patch(Circle(goal, success_distance, fc=c["goal"], ec="none", alpha=0.06, zorder=0))
    # candidates and lookahead nodes of every decision (the current one's drawn larger below)
    past_c = [s.candidates for s in steps if len(s.candidates)]
    past_l = [s.lookahead for s in steps if len(s.lookahead)]
    cand_kw = {"color": c["candidate"], "ls": "none", "marker": "o", "mec": "black", "mew": 0.5}
    look_kw = {"color": c["lookahead"], "ls": "none", "marker": "D", "mec": "white", "mew": 0.4}
    now = trace.candidates if trace is not None else None
    any_c = bool(past_c) or (now is not None and len(now.positions) > 0)
    any_l = bool(past_l) or (now is not None and len(now.lookahead_positions) > 0)
    hc = Line2D([], [], ms=6, label="candidates" + ("" if any_c else " (none)"), **cand_kw)
    hl = Line2D([], [], ms=5, label="lookahead nodes" + ("" if any_l else " (none)"), **look_kw)
    if past_c:
        p = _xy(np.concatenate(past_c))
        ax.plot(
            p[:, 0], p[:, 1], ms=5, alpha=0.55 if trace is not None else 0.9, zorder=7, **cand_kw
        )
        avoid.append(p)
    if past_l:
        p = _xy(np.concatenate(past_l))
        ax.plot(
            p[:, 0], p[:, 1], ms=4, alpha=0.55 if trace is not None else 0.9, zorder=7, **look_kw
        )
        avoid.append(p)
    dec = [_xy(s.position)[0] for s in steps]
    if trace is not None:
        dec.append(_xy(trace.observation.position)[0])
    if dec:
        d = np.stack(dec)
        ax.plot(d[:, 0], d[:, 1], ls="none", marker="s", ms=5, color=c["decision"], zorder=8)
        avoid.append(d)
        for k, p in enumerate(d):
            labels.append(
                LabelRequest(str(k + 1), (float(p[0]), float(p[1])), 7.0, "bold", "black", 3)
            )
    if trace is not None:
        cand = trace.candidates
        cp = _xy(cand.positions.detach().cpu().numpy()) if len(cand.positions) else None
        lp = (
            _xy(cand.lookahead_positions.detach().cpu().numpy())
            if len(cand.lookahead_positions)
            else None
        )
        probs = trace.probabilities
        if lp is not None:
            parent = cand.lookahead_parent.cpu().numpy()
            for i, q in enumerate(lp):
                a = cp[int(parent[i])]
                ax.plot([a[0], q[0]], [a[1], q[1]], color=c["lookahead"], lw=0.8, zorder=8)
            ax.plot(lp[:, 0], lp[:, 1], ms=6, zorder=9, **look_kw)
            avoid.append(lp)
        if cp is not None:
            here = _xy(trace.observation.position)[0]
            for q in cp:
                ax.plot([here[0], q[0]], [here[1], q[1]], color=c["candidate"], lw=0.8, zorder=8)
            ax.plot(cp[:, 0], cp[:, 1], ms=9, zorder=10, **cand_kw)
            avoid.append(cp)
            for m, q in enumerate(cp):
                node = trace.candidate_nodes[m] if m < len(trace.candidate_nodes) else None
                p = probs[node + 1] if node is not None and node + 1 < len(probs) else math.nan
                labels.append(
                    LabelRequest(
                        f"c{m} {p:.2f}", (float(q[0]), float(q[1])), 7.5, "bold", "#8A4B00", 4
                    )
                )
        if trace.action > 0 and trace.action - 1 < len(trace.node_positions):
            t = _xy(trace.node_positions[trace.action - 1])[0]
            ax.plot(
                *t, ls="none", marker="o", ms=17, mfc="none", mec=c["agent"], mew=2.0, zorder=11
            )
            handles.append(
                legend_marker("chosen node", "o", c["agent"], 11, mfc="none", mec=c["agent"], mew=2)
            )
    ax.plot(*start, ls="none", marker="o", ms=10, color=c["start"], mec="black", zorder=12)
    ax.plot(*goal, ls="none", marker="*", ms=16, color=c["goal"], mec="black", mew=0.6, zorder=12)
    avoid += [start[None], goal[None]]
    if trace is None and len(traj):
        ax.plot(*traj[-1], ls="none", marker="X", ms=10, color=c["stop"], mec="white", zorder=12)
        avoid.append(traj[-1:])
    handles = [
        legend_marker("start", "o", c["start"], mec="black"),
        legend_marker("goal", "*", c["goal"], 12, mec="black"),
        legend_line(
            f"success radius ({success_distance:g} m; SR counts geodesic distance)",
            c["goal"],
            ls="--",
            lw=1.4,
        ),
        *handles,
    ]
    if trace is None and len(traj):
        handles.append(legend_marker("where it stopped", "X", c["stop"], mec="white"))
    handles += [legend_marker("decision points (numbered)", "s", c["decision"], 5), hc, hl]
    return handles, labels, avoid


def _metric_line(metrics: Any) -> str:
    if hasattr(metrics, "as_dict"):
        v = metrics.as_dict()
        return (
            f"SR {100 * v['sr']:.0f}  SPL {100 * v['spl']:.1f}  OSR {100 * v['osr']:.0f}  "
            f"NE {v['ne']:.2f} m  TL {v['tl']:.2f} m  nDTW {100 * v['ndtw']:.1f}"
        )
    reason = getattr(metrics, "reason", None)
    return f"episode failed: {reason}" if reason else ""


def _header(fig: Any, lines: Sequence[tuple[str, dict[str, Any]]], top: float) -> None:
    """Text lines from the top of the figure (``top`` inches from its top edge)."""
    h = fig.get_figheight()
    y = h - top
    for text, kw in lines:
        size = kw.get("fontsize", 9)
        n = text.count("\n") + 1
        fig.text(0.012, y / h, text, va="top", ha="left", **kw)
        y -= n * size * 1.35 / 72.0 + 0.04


def _wrap(text: str, width_in: float, fontsize: float) -> str:
    chars = max(30, int(width_in * 72.0 / (0.52 * fontsize)))
    return textwrap.fill(text, chars)


def _header_height(lines: Sequence[tuple[str, dict[str, Any]]]) -> float:
    return sum((t.count("\n") + 1) * kw.get("fontsize", 9) * 1.35 / 72.0 + 0.04 for t, kw in lines)


def _variant_name(variant: str | None) -> str:
    return {
        "single_view": "single-view candidates",
        "hnr_lookahead": "HNR lookahead",
        "gt_lookahead": "ground-truth lookahead",
    }.get(variant or "", variant or "")


def episode_map_figure(
    world: Any,
    episode: Any,
    result: Any,
    success_distance: float = 3.0,
    variant: str | None = None,
    max_decisions: int | None = None,
    map_width_in: float = 7.0,
) -> Any:
    """The top-down map of a finished episode (`vln_policy.agent.EpisodeResult`).

    Args:
        world: the episode's `hnr_taichi.world.World`.
        episode: the `vln_policy.episodes.Episode` (start, goal, reference path, instruction).
        result: the agent's `EpisodeResult` (trajectory, steps, metrics).
        success_distance: radius of the goal's success circle (m).
        variant: the candidate representation, for the header.
        max_decisions: the decision budget, for the header.
    """
    w, h = map_axes_size(world, map_width_in)
    if h > 8.0:
        w, h = w * 8.0 / h, 8.0
    legend_w, left, bottom = 2.7, 0.65, 0.5
    fig_w = left + w + legend_w + 0.1
    n = len(result.steps)
    budget = f" of {max_decisions}" if max_decisions else ""
    title = f"episode {episode.episode_id} in {episode.scene_id}"
    if variant:
        title += f"  |  {_variant_name(variant)}"
    title += f"  |  {n} decisions{budget}, {result.n_actions} actions"
    lines = [
        (title, {"fontsize": 10.5, "fontweight": "bold"}),
        (_metric_line(result.metrics), {"fontsize": 9.5}),
        (
            _wrap("Instruction: " + episode.instruction_text, fig_w - 0.2, 9.0),
            {"fontsize": 9.0, "style": "italic"},
        ),
    ]
    top = 0.12 + _header_height(lines) + 0.1
    fig_h = top + h + bottom
    with plot_style():
        fig = new_figure(fig_w, fig_h, dpi=120)
        ax = fig.add_axes((left / fig_w, bottom / fig_h, w / fig_w, h / fig_h))
        handles, labels, avoid = _draw_navigation(
            ax, world, episode, result.trajectory, result.steps, success_distance
        )
        place_labels(ax, labels, np.concatenate(avoid) if avoid else None)
        fig.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=((left + w + 0.15) / fig_w, (bottom + h) / fig_h),
            frameon=True,
            title="map",
            alignment="left",
        )
        _header(fig, lines, 0.12)
    return fig


def draw_map(
    world: Any,
    result: Any,
    episode: Any,
    path: Path,
    success_distance: float = 3.0,
    variant: str | None = None,
    max_decisions: int | None = None,
) -> Path:
    """Top-down map PNG at ``path`` (`episode_map_figure` of the `EpisodeResult` ``result``):
    start, goal and success radius, reference path, agent path, numbered decision points,
    candidates and lookahead nodes, with a legend, labels placed without overlap and the
    instruction. Returns the path written."""
    fig = episode_map_figure(
        world, episode, result, success_distance, variant=variant, max_decisions=max_decisions
    )
    return save_figure(fig, path)


def draw_cloud(cloud_npz: Path, path: Path, floor_z: float, trajectory: np.ndarray) -> Path:
    """open3d offscreen PNG of a saved feature cloud (PCA colours, ceiling cut) with the path.

    Runs in a child process: open3d's offscreen renderer can crash (SIGSEGV) in a process that
    already holds open3d raycasting scenes and Taichi/LLVM state; a child keeps the command
    alive and reports the failure.
    """
    import subprocess

    t = np.asarray(trajectory, float).reshape(-1, 3)
    if len(t) > 1:  # a zero-length line crashes open3d's renderer: drop repeated points
        t = t[np.r_[True, np.linalg.norm(np.diff(t, axis=0), axis=1) > 1e-6]]
    traj = path.with_suffix(".trajectory.npy")
    np.save(traj, t)
    code = (
        "import sys, numpy as np\n"
        "from hnr_taichi.feature_cloud import FeatureCloud\n"
        "from hnr_taichi.world.visualize import path_to_open3d, render_scene_png\n"
        "cloud = FeatureCloud.load(sys.argv[1]); zmax = float(sys.argv[3])\n"
        "pc = cloud.to_open3d('pca')\n"
        "keep = np.nonzero(np.asarray(pc.points)[:, 2] < zmax)[0]\n"
        "geoms = [pc.select_by_index(keep.tolist())]\n"
        "t = np.load(sys.argv[4])\n"
        "if len(t) > 1: geoms.append(path_to_open3d(t + [0, 0, 0.1]))\n"
        "render_scene_png(geoms, sys.argv[2], 800, 600, point_size=6.0)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, str(cloud_npz), str(path), str(floor_z + 2.0), str(traj)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    traj.unlink(missing_ok=True)
    if proc.returncode != 0 or not path.is_file():
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        raise RuntimeError(
            f"open3d offscreen rendering failed (exit code {proc.returncode}): {' | '.join(tail)}"
        )
    return path


# ----------------------------------------------------------------------------- decisions


@dataclass
class CandidateViews:
    """What a decision panel shows of one candidate."""

    label: str  # "c0", ...
    probability: float  # the policy's probability of going to this candidate's node
    distance: float  # metres from the agent
    angle_deg: float  # direction relative to the agent's heading (counter-clockwise)
    real: np.ndarray | None  # [12, h, w, 3] uint8 real views of the candidate's panorama
    predicted: np.ndarray | None = None  # [12, h', w', 3] predicted views (uint8 or [0, 1])
    predicted_name: str = ""  # what produced them ("HNR RGB-D branch")
    cosine: np.ndarray | None = None  # [12] predicted vs real view embedding cosine
    chosen: bool = False  # the agent goes here
    note: str = ""  # e.g. "merged with node 3"


def _strip(views: np.ndarray) -> np.ndarray:
    v = np.asarray(views)
    if v.dtype != np.uint8:
        v = (np.clip(v, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.concatenate(list(v), axis=1)


def _view_captions(
    ax: Any,
    texts: Sequence[str],
    view_width: float,
    y: float,
    fontsize: float,
    alpha: float,
    pad: float,
) -> None:
    """One white caption on a dark box at the bottom of each view of a strip of views."""
    for k, text in enumerate(texts):
        ax.text(
            (k + 0.5) * view_width,
            y,
            text,
            ha="center",
            va="bottom",
            fontsize=fontsize,
            color="white",
            bbox={"fc": "black", "alpha": alpha, "pad": pad, "ec": "none"},
        )


def _image_row(ax: Any, views: np.ndarray, name: str, colour: str = "black") -> None:
    strip = _strip(views)
    ax.imshow(strip, interpolation="nearest" if strip.shape[0] < 64 else "antialiased")
    w = strip.shape[1] / N_VIEWS
    for k in range(1, N_VIEWS):
        ax.axvline(k * w - 0.5, color="white", lw=0.6)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.grid(False)
    for s in ax.spines.values():
        s.set_visible(True)
        s.set_color("#808080")
    ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=7.5, color=colour)


def decision_figure(
    trace: Any,
    candidates: Sequence[CandidateViews],
    success_distance: float = 3.0,
    variant: str | None = None,
    note: str = "",
) -> Any:
    """One decision: header (instruction, decision / budget, STOP and chosen node
    probabilities), the observed panorama (candidates' directions marked), the map so far
    (current candidates labelled with their probability, the chosen node ringed) and for
    each candidate its real views beside the predicted ones.

    Args:
        trace: the `vln_policy.agent.DecisionTrace`.
        candidates: `CandidateViews`, one per candidate of the trace (in its order).
        note: what the policy sees of a candidate, for the header.
    """
    env = trace.env
    world, episode = env.world, env.episode
    obs = trace.observation
    probs = trace.probabilities
    map_w, map_h = map_axes_size(world, 6.2)
    if map_h > 7.5:
        map_w, map_h = map_w * 7.5 / map_h, 7.5
    view_in = 0.62  # inches per candidate view
    right_w = N_VIEWS * view_in + 1.3
    fig_w = 0.65 + map_w + 0.35 + right_w
    rows_per_cand = 2 if any(c.predicted is not None for c in candidates) else 1
    cand_h = len(candidates) * (rows_per_cand * view_in + 0.42) + 0.1
    pano_h = fig_w / N_VIEWS * 0.92 * (obs.rgb.shape[1] / obs.rgb.shape[2])
    if trace.action == 0:
        what = f"STOP (p = {probs[0]:.2f})"
    elif trace.action > 0:
        node = trace.action - 1
        chosen = [c for c, n in zip(candidates, trace.candidate_nodes, strict=False) if n == node]
        where = chosen[0].label if chosen else f"map node {node} (an earlier candidate)"
        what = f"go to {where} (p = {probs[trace.action]:.2f}); STOP p = {probs[0]:.2f}"
    else:
        what = "(action not chosen yet)"
    title = (
        f"episode {episode.episode_id} in {episode.scene_id}  |  {_variant_name(variant)}  |  "
        f"decision {trace.decision + 1} of at most {trace.max_decisions}  |  {what}"
    )
    d_goal = float(np.linalg.norm(_xy(obs.position)[0] - _xy(episode.goal_position)[0]))
    lines = [
        (title, {"fontsize": 10.5, "fontweight": "bold"}),
        (
            f"agent at ({obs.position[0]:.2f}, {obs.position[1]:.2f}) m, heading "
            f"{math.degrees(trace.heading):.0f} deg, {d_goal:.2f} m from the goal (straight "
            f"line); {len(candidates)} candidates. {note}",
            {"fontsize": 9.0},
        ),
        (
            _wrap("Instruction: " + episode.instruction_text, fig_w - 0.2, 9.0),
            {"fontsize": 9.0, "style": "italic"},
        ),
    ]
    head_h = 0.12 + _header_height(lines) + 0.05
    legend_h = 0.35 + 0.2 * 4  # below the map: 3 columns, at most 4 rows
    body_h = max(map_h + 0.5 + legend_h, cand_h)
    fig_h = head_h + pano_h + 0.45 + body_h + 0.1
    with plot_style():
        fig = new_figure(fig_w, fig_h, dpi=100)
        # observed panorama
        pano_y = fig_h - head_h - pano_h - 0.2
        ax = fig.add_axes((0.02, pano_y / fig_h, 0.96, pano_h / fig_h))
        _image_row(ax, obs.rgb, "")
        strip_w = obs.rgb.shape[2]
        ax.set_title(
            "observed panorama: view k looks at heading + k x 30 deg (counter-clockwise)",
            fontsize=9,
            loc="left",
        )
        captions = [f"{30 * k} deg" for k in range(N_VIEWS)]
        _view_captions(ax, captions, strip_w, obs.rgb.shape[1] * 0.97, 7, 0.45, 1)
        for cv in candidates:
            k = int(round(cv.angle_deg / 30.0)) % N_VIEWS
            colour = MAP_COLOURS["agent"] if cv.chosen else "#8A4B00"
            ax.text(
                (k + 0.5) * strip_w,
                obs.rgb.shape[1] * 0.04,
                cv.label,
                ha="center",
                va="top",
                fontsize=8,
                fontweight="bold",
                color="white",
                bbox={"fc": colour, "alpha": 0.85, "pad": 1.5, "ec": "none"},
            )
        # map so far
        top = pano_y - 0.45
        ax = fig.add_axes((0.65 / fig_w, (top - map_h) / fig_h, map_w / fig_w, map_h / fig_h))
        handles, labels, avoid = _draw_navigation(
            ax, world, episode, env.trajectory_array(), trace.steps, success_distance, trace
        )
        ax.set_title(
            "map so far (c = candidates with the policy's probability)", fontsize=9, loc="left"
        )
        place_labels(ax, labels, np.concatenate(avoid) if avoid else None)
        fig.legend(
            handles=handles,
            loc="upper left",
            ncols=3,
            fontsize=7,
            bbox_to_anchor=(0.65 / fig_w, (top - map_h - 0.45) / fig_h),
        )
        # candidates: real views beside the predicted ones
        x0 = 0.65 + map_w + 0.35 + 1.2
        y = top
        for cv in candidates:
            colour = MAP_COLOURS["agent"] if cv.chosen else "black"
            head = (
                f"{cv.label}: p = {cv.probability:.2f}{'  <- chosen' if cv.chosen else ''}   "
                f"{cv.distance:.2f} m at {cv.angle_deg:+.0f} deg   {cv.note}"
            )
            fig.text(
                (x0 - 1.1) / fig_w,
                (y - 0.05) / fig_h,
                head,
                fontsize=8.5,
                va="top",
                fontweight="bold",
                color=colour,
            )
            y -= 0.3
            rows = ((cv.real, "real"), (cv.predicted, cv.predicted_name or "predicted"))
            for r, (images, name) in enumerate(rows):
                if images is not None:
                    box = (x0 / fig_w, (y - view_in) / fig_h)
                    a = fig.add_axes((*box, N_VIEWS * view_in / fig_w, view_in / fig_h))
                    _image_row(a, images, name, colour)
                    if r == 1 and cv.cosine is not None:
                        pw = _strip(images).shape[1] / N_VIEWS
                        ph = np.asarray(images).shape[1]
                        captions = [f"cos {v:.2f}" for v in np.asarray(cv.cosine, float)]
                        _view_captions(a, captions, pw, ph * 0.97, 6.5, 0.5, 0.8)
                y -= view_in
            y -= 0.12
        if not candidates:
            fig.text(
                (x0 - 1.1) / fig_w,
                (top - 0.1) / fig_h,
                "no candidate at this decision",
                fontsize=9,
                va="top",
            )
        _header(fig, lines, 0.12)
    return fig


# ----------------------------------------------------------------------------- vln-eval

_METRICS = (("sr", "SR"), ("spl", "SPL"), ("ndtw", "nDTW"))


def navigation_results_figure(
    rows: Sequence[Mapping[str, Any]], paired: Sequence[Mapping[str, Any]] = ()
) -> Any:
    """``vln-eval``'s configurations (``results.json["configurations"]``, in display order):
    SR, SPL and nDTW in % with their 95 % bootstrap intervals (over paths), one panel each;
    with ``paired`` (``results.json["paired_differences"]``) a second row of the paired
    differences against the baseline, intervals and a zero line."""
    if not rows:
        raise ValueError("rows: expected at least one configuration, got none")
    names = [
        f"{r['name']}\n(n={r['summary']['n_valid']}, paths={r['summary'].get('n_paths', '?')})"
        for r in rows
    ]
    paired = [d for d in paired if all(k in d.get("mean", {}) for k, _ in _METRICS)]
    n_rows = 2 if paired else 1
    height = 0.55 * len(rows) + 1.4 + (0.55 * len(paired) + 1.4 if paired else 0.0)
    with plot_style():
        fig = new_figure(13.0, max(3.0, height), dpi=120)
        ratios = [len(rows) + 1.5] + ([len(paired) + 1.5] if paired else [])
        axes = fig.subplots(n_rows, 3, squeeze=False, gridspec_kw={"height_ratios": ratios})
        y = np.arange(len(rows))[::-1]
        for col, (key, label) in enumerate(_METRICS):
            ax = axes[0, col]
            for i, r in enumerate(rows):
                mean = r["summary"]["mean"].get(key)
                ci = r["summary"]["ci"].get(key)
                if mean is None:
                    continue
                colour = COLOURS[i % len(COLOURS)]
                m = 100.0 * mean
                if ci is not None:
                    lo, hi = 100.0 * ci[0], 100.0 * ci[1]
                    interval_row(ax, m, lo, hi, y[i], colour, f" {m:.1f} [{lo:.1f}, {hi:.1f}]")
                else:
                    ax.plot(m, y[i], "o", color=colour)
            ax.set_yticks(y)
            ax.set_yticklabels(names if col == 0 else [""] * len(names), fontsize=8)
            ax.set_ylim(-0.7, len(rows) - 0.3)
            ax.set_xlabel(f"{label} (%)")
            ax.set_title(f"{label}, 95 % interval")
            ax.set_xlim(left=min(0.0, ax.get_xlim()[0]))
        if paired:
            colour_of = {r["name"]: COLOURS[i % len(COLOURS)] for i, r in enumerate(rows)}
            yp = np.arange(len(paired))[::-1]
            pnames = [f"{d['name']}\n- {d['baseline']}" for d in paired]
            for col, (key, label) in enumerate(_METRICS):
                ax = axes[1, col]
                ax.axvline(0.0, color="black", lw=0.8)
                for i, d in enumerate(paired):
                    m = 100.0 * d["mean"][key]
                    lo, hi = (100.0 * v for v in d["ci"][key])
                    colour = colour_of.get(d["name"], COLOURS[(i + 1) % len(COLOURS)])
                    text = f" {m:+.1f} [{lo:+.1f}, {hi:+.1f}]"
                    interval_row(ax, m, lo, hi, yp[i], colour, text, marker="D")
                ax.set_yticks(yp)
                ax.set_yticklabels(pnames if col == 0 else [""] * len(pnames), fontsize=7.5)
                ax.set_ylim(-0.7, len(paired) - 0.3)
                ax.set_xlabel(f"d{label} (points)")
                ax.set_title(f"paired difference in {label}, 95 % interval")
        unit = rows[0]["summary"].get("bootstrap_unit", "episode")
        fig.suptitle(
            f"Navigation results: means with 95 % bootstrap intervals (resampled by {unit})",
            fontsize=11,
        )
        fig.set_layout_engine("constrained")
    return fig
