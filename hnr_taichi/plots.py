"""Figures drawn with matplotlib (Agg, headless): one shared style, HNR's evaluation curves,
training curves from a run's log, and the top-down map of a world with labels that do not
overlap.

Figures are built on `matplotlib.figure.Figure` with an explicit Agg canvas, never through
pyplot: importing or calling this module selects no backend and changes no rcParams of the
importer (the style is applied inside `plot_style`, a context).

- `plot_style`, `new_figure`, `save_figure`, `COLOURS`, `MAP_COLOURS`: the shared look.
- `place_labels`: greedy placement of text labels over candidate offsets, checking the
  rendered bounding boxes against each other, the axes and points to keep clear; a label moved
  off its anchor gets a leader line.
- `draw_world_map`: navigable floor, walls, rooms and furniture of a
  :class:`~hnr_taichi.world.World` in metres (the caller places the labels it returns);
  `world_map_figure`: the whole map with labels, a legend and an optional path.
- `hnr_eval_figure`: ``hnr-eval``'s cosine similarity by candidate distance.
- `training_log_figure`: the curves of a run's ``log.jsonl`` (see `hnr_taichi.runlog`).

Example::

    from hnr_taichi.plots import plot_style, new_figure, save_figure
    with plot_style():
        fig = new_figure(6, 4)
        ax = fig.add_subplot()
        ax.plot([0, 1], [1, 0], label="loss")
        save_figure(fig, "loss.png")
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "COLOURS",
    "MAP_COLOURS",
    "LabelRequest",
    "draw_world_map",
    "hnr_eval_figure",
    "map_axes_size",
    "new_figure",
    "place_labels",
    "plot_style",
    "save_figure",
    "training_log_figure",
    "world_map_figure",
]

#: Okabe-Ito colours (distinguishable with colour-blindness), the default line cycle
COLOURS = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#000000")

#: what each mark of a navigation map means, one colour each, everywhere
MAP_COLOURS = {
    "agent": "#D62728",  # the agent's low-level path
    "start": "#2CA02C",
    "stop": "#1F4FD8",  # where the agent stopped
    "goal": "#C2188B",  # goal and its success radius
    "reference": "#505050",  # the reference path
    "candidate": "#FF8C00",
    "lookahead": "#7B3FBF",
    "decision": "#000000",  # the agent's position at each decision
    "wall": "#3C3C3C",
    "off_floor": "#C8C8C8",  # free but too close to a wall for the agent's centre
}

_STYLE: dict[str, Any] = {
    "figure.facecolor": "white",
    "savefig.facecolor": "white",
    "axes.facecolor": "white",
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.titlesize": 10,
    "axes.titleweight": "bold",
    "axes.labelsize": 9,
    "font.size": 9,
    "legend.fontsize": 8,
    "legend.framealpha": 0.9,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "lines.linewidth": 1.6,
    "lines.markersize": 5,
    "image.interpolation": "nearest",
}


@contextlib.contextmanager
def plot_style() -> Iterator[None]:
    """The project's matplotlib style, for the figures built (and saved) inside the context."""
    import matplotlib as mpl
    from cycler import cycler

    with mpl.rc_context({**_STYLE, "axes.prop_cycle": cycler(color=list(COLOURS))}):
        yield


def new_figure(width: float, height: float, dpi: float = 110) -> Any:
    """A `matplotlib.figure.Figure` of ``width x height`` inches on an Agg canvas (headless,
    no pyplot, no global backend change)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not (width > 0 and height > 0):
        raise ValueError(f"width, height: expected positive inches, got {width!r}, {height!r}")
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


_TEXT_BOX = {"fc": "white", "ec": "none", "alpha": 0.85, "pad": 0.6}


def legend_marker(label: str, marker: str, colour: Any, ms: float = 8, **kw: Any) -> Any:
    """A legend entry that is a marker only (``Line2D`` without a line)."""
    from matplotlib.lines import Line2D

    return Line2D([], [], ls="none", marker=marker, ms=ms, color=colour, label=label, **kw)


def legend_line(label: str, colour: Any, **kw: Any) -> Any:
    """A legend entry that is a line (``Line2D`` without markers)."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color=colour, label=label, **kw)


def interval_row(
    ax: Any, mean: float, lo: float, hi: float, y: float, colour: Any, text: str, marker: str = "o"
) -> None:
    """One estimate with its interval as a horizontal error bar at height ``y``, its numbers
    written above the bar's right end."""
    ax.errorbar(
        mean,
        y,
        xerr=[[mean - lo], [hi - mean]],
        fmt=marker,
        color=colour,
        capsize=4,
        ms=6 if marker == "o" else 5,
        lw=1.6,
    )
    ax.text(hi, y + 0.18, text, fontsize=7.5, va="bottom", ha="right", color=colour, bbox=_TEXT_BOX)


def save_figure(fig: Any, path: str | Path, dpi: float | None = None) -> Path:
    """Write ``fig`` as a PNG (atomically: a killed write leaves the previous file)."""
    from hnr_taichi.files import atomic_write_bytes

    buf = io.BytesIO()
    with plot_style():
        fig.savefig(buf, format="png", dpi=dpi or fig.dpi)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- labels


@dataclass(frozen=True)
class LabelRequest:
    """A text label to place near ``anchor`` (data coordinates)."""

    text: str
    anchor: tuple[float, float]
    fontsize: float = 7.0
    weight: str = "normal"
    colour: str = "black"
    priority: int = 0  # higher first (placed where it wants before the others)


# offsets in points: the anchor itself, then rings of 8 directions further out
_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (-1, 1), (1, -1), (-1, -1))
_RADII = (7.0, 13.0, 20.0, 30.0, 42.0, 56.0)


def _offsets() -> list[tuple[float, float]]:
    out = [(0.0, 0.0)]
    for r in _RADII:
        for dx, dy in _DIRECTIONS:
            n = math.hypot(dx, dy)
            out.append((r * dx / n, r * dy / n))
    return out


def _alignment(dx: float, dy: float) -> tuple[str, str]:
    ha = "center" if abs(dx) < 1e-6 else ("left" if dx > 0 else "right")
    va = "center" if abs(dy) < 1e-6 else ("bottom" if dy > 0 else "top")
    return ha, va


def _overlap(a: Any, b: Any) -> float:
    w = min(a.x1, b.x1) - max(a.x0, b.x0)
    h = min(a.y1, b.y1) - max(a.y0, b.y0)
    return max(0.0, w) * max(0.0, h)


def place_labels(
    ax: Any,
    labels: Sequence[LabelRequest],
    avoid_points: Any = None,
    avoid_radius_px: float = 5.0,
    pad_px: float = 1.5,
) -> list[Any]:
    """Place text labels without overlap (greedy, highest priority first).

    Each label tries its anchor, then offsets on rings of growing radius; a position is taken
    when the label's rendered bounding box (padded by ``pad_px``) overlaps no placed label, no
    point of ``avoid_points`` (``[n, 2]`` data coordinates, kept clear by ``avoid_radius_px``)
    and stays inside the axes. If no position is free the least-overlapping one is taken. A
    label away from its anchor gets a thin leader line.

    Call it after the axes' limits, aspect and position are final (the figure's layout must
    not move the axes afterwards). Returns the `matplotlib.text.Annotation` artists, in the
    order of ``labels``; each has ``gid="label"``.
    """
    from matplotlib.transforms import Bbox, ScaledTranslation

    fig = ax.figure
    ax.apply_aspect()
    renderer = fig.canvas.get_renderer()
    axes_box = ax.get_window_extent(renderer)
    px_per_pt = fig.dpi / 72.0
    blockers: list[Any] = []
    if avoid_points is not None:
        pts = np.asarray(avoid_points, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(1)]
        if len(pts):
            disp = ax.transData.transform(pts)
            r = avoid_radius_px
            blockers = [Bbox([[x - r, y - r], [x + r, y + r]]) for x, y in disp]
    placed: list[Any] = []
    order = sorted(range(len(labels)), key=lambda i: -labels[i].priority)
    out: list[Any] = [None] * len(labels)
    offsets = _offsets()
    box_style = {"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.75}
    for i in order:
        lab = labels[i]
        style = {"fontsize": lab.fontsize, "fontweight": lab.weight, "color": lab.colour}
        probe = ax.text(*lab.anchor, lab.text, **style)
        best, best_cost = (0.0, 0.0, None), math.inf
        for dx, dy in offsets:
            ha, va = _alignment(dx, dy)
            probe.set_transform(
                ax.transData + ScaledTranslation(dx / 72.0, dy / 72.0, fig.dpi_scale_trans)
            )
            probe.set_ha(ha)
            probe.set_va(va)
            box = probe.get_window_extent(renderer).padded(pad_px * px_per_pt)
            cost = sum(_overlap(box, p) for p in placed) + sum(_overlap(box, b) for b in blockers)
            if (
                box.x0 < axes_box.x0
                or box.x1 > axes_box.x1
                or box.y0 < axes_box.y0
                or box.y1 > axes_box.y1
            ):
                cost += 1e6
            if cost < best_cost - 1e-9:
                best, best_cost = (dx, dy, box), cost
            if cost == 0.0:
                break
        probe.remove()
        dx, dy, box = best
        ha, va = _alignment(dx, dy)
        leader = None
        if dx or dy:
            leader = {"arrowstyle": "-", "lw": 0.5, "color": "#606060", "shrinkA": 0, "shrinkB": 1}
        ann = ax.annotate(
            lab.text,
            xy=lab.anchor,
            xytext=(dx, dy),
            textcoords="offset points",
            ha=ha,
            va=va,
            zorder=20,
            annotation_clip=False,
            bbox=box_style,
            arrowprops=leader,
            **style,
        )
        ann.set_gid("label")
        placed.append(box)
        out[i] = ann
    return out


# ----------------------------------------------------------------------------- world map


def _occupancy_rgba(grid: Any) -> np.ndarray:
    """``[ny, nx, 4]`` picture of the grid (row 0 = lowest y): walls and furniture opaque,
    free cells the agent's centre cannot use light grey, navigable cells transparent."""
    free = np.asarray(grid.free, bool).T
    nav = np.asarray(grid.navigable, bool).T
    img = np.zeros((*free.shape, 4), np.float32)

    def rgb(hex_colour: str) -> np.ndarray:
        h = hex_colour.lstrip("#")
        return np.array([int(h[k : k + 2], 16) / 255.0 for k in (0, 2, 4)], np.float32)

    img[~free, :3] = rgb(MAP_COLOURS["wall"])
    img[~free, 3] = 1.0
    off = free & ~nav
    img[off, :3] = rgb(MAP_COLOURS["off_floor"])
    img[off, 3] = 0.55
    return img


def draw_world_map(ax: Any, world: Any, labels: bool = True) -> list[LabelRequest]:
    """Draw the top-down map of ``world`` on ``ax`` in metres (x right, y up, equal aspect):
    room floors (their colours, light), walls and furniture (the occupancy grid), furniture
    footprints in their colours, and the floor the agent cannot use (grey).

    Returns the label requests (room type and id, furniture category) for `place_labels`;
    the caller places them once everything is drawn. Empty when ``labels`` is False or the
    world has no house spec (a loaded mesh).
    """
    from matplotlib.patches import Polygon

    grid = world.occupancy
    nx, ny = grid.shape
    c = float(grid.cell_size)
    ox, oy = (float(v) for v in grid.origin)
    extent = (ox, ox + nx * c, oy, oy + ny * c)
    requests: list[LabelRequest] = []
    spec = getattr(world, "spec", None)
    if spec is not None:
        for room in spec.rooms:
            poly = np.asarray(room.polygon, float)
            colour = np.asarray(room.floor_colour, float)[:3] / 255.0
            ax.add_patch(Polygon(poly, closed=True, fc=(*colour, 0.35), ec="none", zorder=0))
            if labels:
                requests.append(
                    LabelRequest(
                        f"{room.type} {room.id}",
                        tuple(poly.mean(0)),
                        fontsize=8.0,
                        weight="bold",
                        colour="#202020",
                        priority=2,
                    )
                )
    ax.imshow(
        _occupancy_rgba(grid),
        origin="lower",
        extent=extent,
        interpolation="nearest",
        zorder=1,
    )
    if spec is not None:
        for obj in spec.objects:
            colour = np.asarray(obj.rgb, float)[:3] / 255.0
            ax.add_patch(
                Polygon(obj.footprint(), closed=True, fc=colour, ec="black", lw=0.5, zorder=2)
            )
            if labels:
                requests.append(
                    LabelRequest(
                        obj.category, tuple(float(v) for v in obj.position[:2]), 6.5, priority=1
                    )
                )
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(False)
    return requests


def map_axes_size(world: Any, width_in: float) -> tuple[float, float]:
    """``(width, height)`` inches of an axes of ``width_in`` showing the whole grid at equal
    aspect (so the axes box is filled)."""
    nx, ny = world.occupancy.shape
    return width_in, width_in * ny / max(1, nx)


def world_map_figure(
    world: Any, path: Any = None, pixels_per_metre: float = 80.0, title: str = ""
) -> Any:
    """The top-down map of ``world`` with labels placed without overlap and a legend; with
    ``path`` (``[n, 2 | 3]``) the path from its start (green) to its end (blue)."""
    if not pixels_per_metre > 0:
        raise ValueError(f"pixels_per_metre: expected > 0, got {pixels_per_metre!r}")
    dpi = 110.0
    nx, _ = world.occupancy.shape
    w, h = map_axes_size(world, max(4.0, nx * world.occupancy.cell_size * pixels_per_metre / dpi))
    left, bottom, top, right = 0.6, 0.5, 0.45 if title else 0.15, 1.9
    fig_w, fig_h = left + w + right, bottom + h + top
    with plot_style():
        fig = new_figure(fig_w, fig_h, dpi=dpi)
        ax = fig.add_axes((left / fig_w, bottom / fig_h, w / fig_w, h / fig_h))
        labels = draw_world_map(ax, world)
        handles = [
            legend_marker("walls, furniture", "s", MAP_COLOURS["wall"]),
            legend_marker("too close to a wall", "s", MAP_COLOURS["off_floor"]),
        ]
        avoid = None
        if path is not None and len(path):
            xy = np.asarray(path, float).reshape(len(path), -1)[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color=MAP_COLOURS["agent"], lw=2.0, zorder=5)
            ax.plot(*xy[0], "o", ms=9, color=MAP_COLOURS["start"], mec="black", zorder=6)
            ax.plot(*xy[-1], "o", ms=9, color=MAP_COLOURS["stop"], mec="black", zorder=6)
            handles += [
                legend_line("path", MAP_COLOURS["agent"], lw=2.0),
                legend_marker("path start", "o", MAP_COLOURS["start"], mec="black"),
                legend_marker("path end", "o", MAP_COLOURS["stop"], mec="black"),
            ]
            avoid = xy
        place_labels(ax, labels, avoid)
        fig.legend(
            handles=handles,
            loc="upper left",
            bbox_to_anchor=((left + w + 0.15) / fig_w, (bottom + h) / fig_h),
        )
        if title:
            fig.text(0.01, 1 - 0.1 / fig_h, title, va="top", fontsize=10, fontweight="bold")
    return fig


# ----------------------------------------------------------------------------- hnr-eval

#: hnr-eval series: key -> (label, colour, marker)
_HNR_SERIES = {
    "hnr": ("HNR", COLOURS[1], "o"),
    "nearest_view": ("nearest observed view (no lookahead)", COLOURS[0], "s"),
    "mean_embedding": ("mean training embedding", "#7F7F7F", "^"),
    "no_pos_embedding": ("HNR without positional embedding", COLOURS[4], "D"),
}


def hnr_eval_figure(result: Mapping[str, Any]) -> Any:
    """``hnr-eval``'s result as a figure: cosine similarity of predicted and real CLIP
    embeddings by the candidate's distance, for whole views and regions (each method a line,
    bins without a value left out), and HNR with K nearest features at inference; the number
    of future views per bin under the axis."""
    bins = list(result["bins"])
    x = np.arange(len(bins))
    ablations = result.get("ablations") or {}
    k_view = {k: v for k, v in (ablations.get("k_view") or {}).items() if v}
    n_panels = 3 if k_view else 2
    counts = (result.get("view") or {}).get("count")
    with plot_style():
        fig = new_figure(4.4 * n_panels, 4.0, dpi=120)
        axes = fig.subplots(1, n_panels, sharey=True)
        panels = [("view", "whole future view"), ("region", "regions (crops)")]
        for ax, (key, title) in zip(axes, panels, strict=False):
            series_styles = dict(_HNR_SERIES)
            for j, name in enumerate(result.get("comparisons") or {}):
                if name not in series_styles:  # hnr-eval --compare: one more line each
                    series_styles[name] = (name, COLOURS[(5 + j) % len(COLOURS)], "v")
            for name, (label, colour, marker) in series_styles.items():
                series = (result.get(key) or {}).get(name)
                if not series:
                    continue
                y = np.array([np.nan if v is None else float(v) for v in series])
                ax.plot(x, y, marker=marker, color=colour, label=label)
            ax.set_title(f"cosine similarity: {title}")
        if k_view:
            ax = axes[2]
            model_k = ablations.get("model_k")
            for j, (k, series) in enumerate(sorted(k_view.items(), key=lambda kv: int(kv[0]))):
                y = np.array([np.nan if v is None else float(v) for v in series])
                trained = " (trained)" if model_k is not None and int(k) == int(model_k) else ""
                ax.plot(
                    x, y, marker="o", color=COLOURS[j % len(COLOURS)], label=f"K = {k}{trained}"
                )
            ax.set_title("HNR view: K nearest features")
        for ax in axes:
            ax.set_xticks(x)
            if counts:
                ax.set_xticklabels([f"{b} m\nn={n}" for b, n in zip(bins, counts, strict=False)])
            else:
                ax.set_xticklabels([f"{b} m" for b in bins])
            ax.set_xlabel("distance of the candidate from the agent")
            ax.legend(loc="lower left")
        axes[0].set_ylabel("cosine similarity (predicted vs real)")
        n_views = result.get("n_future_views")
        fig.suptitle(
            "HNR: predicted vs real CLIP embeddings of future views"
            + (f" ({n_views} views)" if n_views is not None else ""),
            fontsize=11,
        )
        fig.set_layout_engine("constrained")
    return fig


# ----------------------------------------------------------------------------- training logs


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average over ``window`` points (shorter at the ends; NaN ignored)."""
    ok = np.isfinite(y)
    v = np.where(ok, y, 0.0)
    c = np.concatenate([[0.0], np.cumsum(v)])
    n = np.concatenate([[0.0], np.cumsum(ok)])
    half = window // 2
    i = np.arange(len(y))
    lo, hi = np.maximum(0, i - half), np.minimum(len(y), i + half + 1)
    count = n[hi] - n[lo]
    return np.where(count > 0, (c[hi] - c[lo]) / np.maximum(count, 1), np.nan)


def _noisy(y: np.ndarray) -> bool:
    """More than 30 points whose step-to-step changes are large against their range."""
    f = y[np.isfinite(y)]
    if len(f) <= 30:
        return False
    span = float(f.max() - f.min())
    return span > 0 and float(np.std(np.diff(f))) > 0.05 * span


def _same_scale(tags: list[str], series: Mapping[str, Any]) -> list[list[str]]:
    """``tags`` in clusters whose median magnitudes are within a factor 20 (in their order)."""

    def scale(tag: str) -> float:
        v = np.abs(np.asarray(series[tag][1], float))
        v = v[np.isfinite(v)]
        return float(np.median(v)) if len(v) else 0.0

    clusters: list[tuple[float, list[str]]] = []
    for tag in tags:
        s = scale(tag)
        for ref, members in clusters:
            lo, hi = sorted((max(s, 1e-12), max(ref, 1e-12)))
            if hi / lo <= 20.0:
                members.append(tag)
                break
        else:
            clusters.append((s, [tag]))
    return [m for _, m in clusters]


def training_log_figure(
    series: Mapping[str, tuple[np.ndarray, np.ndarray]],
    step_label: str = "step",
    title: str = "",
    resumes: Sequence[float] = (),
) -> Any:
    """Training curves: one panel per tag group (``loss/...``, ``optim/...``,
    ``throughput/...``, ``train/...``, ``eval/...``), every tag of the group a line against the
    step; a group's tags of scales more than a factor 20 apart (the learning rate beside the
    gradient norm) get panels of their own. Noisy series (more than 30 points) get a centred
    moving average over the raw one. Losses that are all positive and span more than a factor
    20 use a log scale. Vertical dotted lines mark resumes.

    Args:
        series: TensorBoard-style tag -> ``(steps [n], values [n])``
            (`hnr_taichi.runlog.log_series`).
        step_label: the x axis's name (step, iteration, epoch).
    """
    by_group: dict[str, list[str]] = {}
    for tag in series:
        by_group.setdefault(tag.split("/", 1)[0] if "/" in tag else "other", []).append(tag)
    order = ["loss", "eval", "train", "optim", "throughput", "data"]
    groups: dict[str, list[str]] = {}
    for g in sorted(by_group, key=lambda g: (order.index(g) if g in order else len(order), g)):
        clusters = [by_group[g]] if g == "loss" else _same_scale(by_group[g], series)
        for c in clusters:
            name = g if len(clusters) == 1 else f"{g}: {', '.join(t.split('/', 1)[-1] for t in c)}"
            groups[name] = c
    names = list(groups)
    if not names:
        raise ValueError("series: expected at least one tag with values, got none")
    n_cols = 2 if len(names) == 4 else min(3, len(names))
    smoothed = False
    n_rows = math.ceil(len(names) / n_cols)
    with plot_style():
        fig = new_figure(4.6 * n_cols, 3.9 * n_rows + 0.6, dpi=110)
        axes = np.atleast_1d(fig.subplots(n_rows, n_cols, squeeze=False)).reshape(-1)
        for ax, group in zip(axes, names, strict=False):
            all_pos, lo, hi = True, math.inf, -math.inf
            for j, tag in enumerate(groups[group]):
                steps, values = (np.asarray(a, float) for a in series[tag])
                colour = COLOURS[j % len(COLOURS)]
                label = tag.split("/", 1)[-1]
                finite = values[np.isfinite(values)]
                if len(finite):
                    all_pos &= bool((finite > 0).all())
                    lo, hi = min(lo, float(finite.min())), max(hi, float(finite.max()))
                if _noisy(values):
                    smoothed = True
                    window = max(5, len(values) // 25) | 1
                    ax.plot(steps, values, color=colour, alpha=0.25, lw=0.8)
                    ax.plot(steps, _smooth(values, window), color=colour, label=label)
                else:
                    ax.plot(
                        steps,
                        values,
                        color=colour,
                        marker="o" if len(values) < 12 else None,
                        label=label,
                    )
            if group == "loss" and all_pos and lo > 0 and hi / lo > 20:
                ax.set_yscale("log")
            for s in resumes:
                ax.axvline(s, color="#909090", ls=":", lw=1.0)
            ax.set_title(group)
            ax.set_xlabel(step_label)
            n = len(groups[group])
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncols=min(3, n))
        for ax in axes[len(names) :]:
            ax.set_visible(False)
        if smoothed:
            title = (title + "\n" if title else "") + (
                "thin: the logged values, thick: their centred moving average (noisy curves)"
            )
        if resumes:
            title += ("\n" if title else "") + "dotted: resumed from a checkpoint"
        if title:
            fig.suptitle(title, fontsize=10)
        fig.set_layout_engine("constrained")
    return fig
