"""Furniture meshes of the synthetic world: one builder per catalog shape.

Every builder returns the parts of one object in its local frame: ``x`` is the direction the
object faces (its front is the ``x = d / 2`` face), the footprint ``[-d/2, d/2] x [-w/2, w/2]``
is centred at the origin and ``z`` runs from 0 to ``h``. Every part stays inside that box to
within 1.5 cm (a bed's headboard rises above its mattress height ``h``), so the object's
footprint, and with it navigability, is the catalog box of the house spec.

Each part carries an RGB colour. The body of an object is drawn in the object's own colour
(the colour its captions name); the details that tell categories apart in real homes (doors
and handles, drawers, legs, basins, burners, screens, keys, books) are darker or lighter
shades of it, or the fixed colours of metal, glass and porcelain. Categories that share a size
range differ by those parts: a cabinet has two doors and a glazed top, a dresser rows of
drawers, a nightstand a drawer over an open niche, a washing machine a round door, a stove a
black hob with burners and an oven window, a sink a basin and a tap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import trimesh

from hnr_taichi import checks

__all__ = ["FURNITURE_SHAPES", "MESH_VERSIONS", "furniture_parts"]

Part = tuple[trimesh.Trimesh, np.ndarray]

METAL = np.array([190, 190, 195], np.uint8)
DARK_METAL = np.array([90, 90, 95], np.uint8)
BLACK = np.array([25, 25, 28], np.uint8)
GLASS = np.array([60, 75, 85], np.uint8)
PORCELAIN = np.array([240, 240, 236], np.uint8)
WOOD = np.array([120, 75, 40], np.uint8)
# book spines and shoes, cycled deterministically
SPINES = np.array(
    [[170, 40, 40], [40, 70, 160], [220, 190, 60], [40, 120, 60], [230, 225, 210], [90, 40, 110]],
    np.uint8,
)
FRONT_GAP = 0.02  # handles, knobs and door panels sit in the front 2 cm of the box


def _box(ext: Any, ctr: Any) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=ext, transform=trimesh.transformations.translation_matrix(ctr)
    )


def _cyl(radius: float, height: float, ctr: Any, sections: int = 12, axis: str = "z") -> Any:
    tf = trimesh.transformations.translation_matrix(ctr)
    if axis == "x":
        tf = tf @ trimesh.transformations.rotation_matrix(np.pi / 2, (0, 1, 0))
    return trimesh.creation.cylinder(radius=radius, height=height, sections=sections, transform=tf)


def shade(rgb: Any, f: float) -> np.ndarray:
    """``rgb`` scaled by ``f`` (clipped to uint8)."""
    return np.clip(np.asarray(rgb, float) * f, 0, 255).astype(np.uint8)


def _detail(c: np.ndarray) -> np.ndarray:
    """A shade of ``c`` that stands out from it: darker for light colours, lighter for dark."""
    return shade(c, 0.62) if float(np.mean(c)) > 110 else shade(c + 50, 1.3)


def _front_body(d: float, w: float, h: float, c: np.ndarray, z0: float = 0.0) -> Part:
    """The carcass of a cabinet-like object: the box minus its front 2 cm, from ``z0`` to h."""
    return _box((d - FRONT_GAP, w, h - z0), (-FRONT_GAP / 2, 0, (z0 + h) / 2)), c


def _panel(d: float, y: float, z: float, width: float, height: float, c: np.ndarray) -> Part:
    """A door or drawer front: 1 cm thick on the body's front face, centred at (y, z)."""
    x = d / 2 - FRONT_GAP + 0.005
    return _box((0.01, width, height), (x, y, z)), c


def _knob(d: float, y: float, z: float, c: np.ndarray = METAL, size: float = 0.035) -> Part:
    return _box((0.01, size, size), (d / 2 - 0.005, y, z)), c


def _bar(
    d: float, y: float, z: float, length: float, vertical: bool, c: np.ndarray = METAL
) -> Part:
    ext = (0.01, 0.025, length) if vertical else (0.01, length, 0.025)
    return _box(ext, (d / 2 - 0.005, y, z)), c


def _legs(
    d: float, w: float, height: float, size: float, c: np.ndarray, inset: float = 0.0
) -> list:
    return [
        (
            _box(
                (size, size, height),
                (sx * (d / 2 - inset - size / 2), sy * (w / 2 - inset - size / 2), height / 2),
            ),
            c,
        )
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]


def _drawer_grid(
    d: float, w: float, z0: float, z1: float, rows: int, cols: int, c: np.ndarray
) -> list[Part]:
    """Drawer fronts (a shade of the body) with a knob each, ``rows x cols`` between z0 and z1."""
    parts: list[Part] = []
    gap = 0.025
    ch = (z1 - z0) / rows
    cw = w / cols
    front = _detail(c)
    for r in range(rows):
        zc = z0 + (r + 0.5) * ch
        for k in range(cols):
            yc = -w / 2 + (k + 0.5) * cw
            parts.append(_panel(d, yc, zc, cw - gap, ch - gap, shade(c, 1.08)))
            parts.append(_knob(d, yc, zc + ch * 0.15, front))
    return parts


# ----------------------------------------------------------------------------- tables, seats


def _table(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    top = 0.04
    leg = min(0.06, 0.2 * min(d, w))
    return [(_box((d, w, top), (0, 0, h - top / 2)), c), *_legs(d, w, h - top, leg, shade(c, 0.6))]


def _coffee_table(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A low table with a shelf between its legs."""
    parts = _table(d, w, h, c)
    leg = min(0.06, 0.2 * min(d, w))
    parts.append((_box((d - 2 * leg, w - 2 * leg, 0.025), (0, 0, 0.12)), shade(c, 0.8)))
    return parts


def _side_table(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A round top on a central post with a round foot."""
    r = min(d, w) / 2
    return [
        (_cyl(r, 0.035, (0, 0, h - 0.0175), sections=20), c),
        (_cyl(0.035, h - 0.06, (0, 0, (h - 0.06) / 2 + 0.025)), shade(c, 0.6)),
        (_cyl(r * 0.6, 0.025, (0, 0, 0.0125), sections=16), shade(c, 0.6)),
    ]


def _desk(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A top on a three-drawer pedestal at one end and two legs at the other, with a modesty
    panel at the back."""
    top = 0.04
    ped_w = min(0.42, 0.38 * w)
    yp = w / 2 - ped_w / 2
    leg = 0.05
    zt = h - top
    parts: list[Part] = [
        (_box((d, w, top), (0, 0, h - top / 2)), c),
        (_box((d - FRONT_GAP, ped_w, zt), (-FRONT_GAP / 2, yp, zt / 2)), shade(c, 0.85)),
        (_box((leg, leg, zt), (d / 2 - leg / 2, -w / 2 + leg / 2, zt / 2)), shade(c, 0.6)),
        (_box((leg, leg, zt), (-d / 2 + leg / 2, -w / 2 + leg / 2, zt / 2)), shade(c, 0.6)),
        (_box((0.02, w - ped_w, zt * 0.5), (-d / 2 + 0.05, -ped_w / 2, zt * 0.7)), shade(c, 0.7)),
    ]
    for k in range(3):
        zc = zt * (k + 0.5) / 3
        parts.append(_panel(d, yp, zc, ped_w - 0.03, zt / 3 - 0.03, shade(c, 1.1)))
        parts.append(_bar(d, yp, zc + 0.04, ped_w * 0.4, vertical=False))
    return parts


def _bench(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """Three seat slats with gaps on two solid end panels joined by a low stretcher."""
    parts: list[Part] = []
    slat = (d - 0.04) / 3
    for k in range(3):
        x = -d / 2 + 0.02 + slat * (k + 0.5)
        parts.append((_box((slat - 0.025, w, 0.035), (x, 0, h - 0.0175)), c))
    for sy in (-1, 1):
        parts.append(
            (
                _box((d * 0.9, 0.05, h - 0.035), (0, sy * (w / 2 - 0.1), (h - 0.035) / 2)),
                shade(c, 0.6),
            )
        )
    parts.append((_box((0.04, w - 0.25, 0.05), (0, 0, 0.12)), shade(c, 0.6)))
    return parts


def _chair(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A dining chair: four legs, a seat and a ladder back (two posts, three rails)."""
    seat = 0.45
    leg = 0.04
    dark = shade(c, 0.6)
    parts: list[Part] = [(_box((d, w, 0.05), (0, 0, seat)), c), *_legs(d, w, seat, leg, dark)]
    xb = -d / 2 + leg / 2
    for sy in (-1, 1):
        parts.append((_box((leg, leg, h - seat), (xb, sy * (w / 2 - leg / 2), (seat + h) / 2)), c))
    for k in range(3):
        z = seat + (h - seat) * (0.35 + 0.3 * k)
        parts.append((_box((0.03, w - 2 * leg, 0.05), (xb, 0, min(z, h - 0.025))), dark))
    return parts


def _office_chair(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A swivel chair: five-star base on casters, a gas column, a padded seat with armrests and
    a tilted back panel."""
    seat = 0.48
    r = min(d, w) / 2
    parts: list[Part] = []
    for k in range(5):
        a = 2 * np.pi * k / 5
        arm = _box((r * 0.95, 0.05, 0.04), (r * 0.475, 0, 0.07))
        arm.apply_transform(trimesh.transformations.rotation_matrix(a, (0, 0, 1)))
        parts.append((arm, BLACK))
        cx, cy = 0.9 * r * np.cos(a), 0.9 * r * np.sin(a)
        parts.append((_cyl(0.03, 0.05, (cx, cy, 0.025), sections=8), DARK_METAL))
    parts.append((_cyl(0.03, seat - 0.1, (0, 0, 0.05 + (seat - 0.1) / 2)), DARK_METAL))
    parts.append((_box((d * 0.85, w * 0.85, 0.08), (0.02, 0, seat)), c))
    for sy in (-1, 1):
        parts.append((_box((d * 0.4, 0.04, 0.2), (0.05, sy * (w / 2 - 0.04), seat + 0.12)), BLACK))
    back = _box((0.06, w * 0.8, h - seat - 0.1), (0, 0, 0))
    back.apply_transform(trimesh.transformations.rotation_matrix(-0.15, (0, 1, 0)))
    back.apply_translation((-d / 2 + 0.08, 0, (seat + 0.1 + h) / 2))
    parts.append((back, c))
    parts.append((_box((0.04, 0.06, 0.2), (-d / 2 + 0.06, 0, seat + 0.06)), BLACK))
    return parts


def _sofa(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A base, back and arms, with one seat cushion per ~0.8 m of width (an armchair has one)."""
    base = 0.32
    arm = min(0.15, 0.15 * w)
    dark = shade(c, 0.6)
    parts: list[Part] = [
        (_box((d, w, base), (0, 0, base / 2)), dark),
        (_box((0.2, w, h - base), (-d / 2 + 0.1, 0, (base + h) / 2)), c),
        (_box((d, arm, 0.28), (0, w / 2 - arm / 2, base + 0.14)), dark),
        (_box((d, arm, 0.28), (0, -w / 2 + arm / 2, base + 0.14)), dark),
    ]
    inner = w - 2 * arm
    n = max(1, int(round(inner / 0.8)))
    cw = inner / n
    for k in range(n):
        y = -inner / 2 + (k + 0.5) * cw
        parts.append((_box((d - 0.22, cw - 0.03, 0.12), (0.1, y, base + 0.06)), shade(c, 1.15)))
    return parts


def _bed(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    frame = 0.3
    return [
        (_box((d, w, frame), (0, 0, frame / 2)), WOOD),
        (_box((d - 0.1, w - 0.06, h - frame), (0.05, 0, (frame + h) / 2)), c),
        (_box((0.08, w, 1.0), (-d / 2 + 0.04, 0, 0.5)), shade(WOOD, 0.8)),
        (_box((0.35, w * 0.7, 0.1), (-d / 2 + 0.3, 0, h + 0.05)), PORCELAIN),
    ]


# ----------------------------------------------------------------------------- storage


def _shelf(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """An open bookcase with rows of books (spines in cycled colours)."""
    parts: list[Part] = [
        (_box((d, 0.03, h), (0, w / 2 - 0.015, h / 2)), c),
        (_box((d, 0.03, h), (0, -w / 2 + 0.015, h / 2)), c),
        (_box((0.02, w, h), (-d / 2 + 0.01, 0, h / 2)), shade(c, 0.6)),
    ]
    n = max(3, int(h / 0.4))
    step = (h - 0.03) / n
    for k in range(n + 1):
        z = min(h - 0.015, 0.015 + k * step)
        parts.append((_box((d, w, 0.03), (0, 0, z)), c))
    inner = w - 0.06
    for k in range(n):
        z0 = 0.03 + k * step
        fill = 0.55 + 0.35 * ((k * 37) % 10) / 10  # share of the row that holds books
        nb = max(3, int(inner * fill / 0.05))
        for b in range(nb):
            bh = step * (0.55 + 0.3 * (((k + 1) * (b + 3) * 7) % 10) / 10)
            y = -inner / 2 + (b + 0.5) * 0.05
            parts.append(
                (_box((d * 0.75, 0.04, bh), (0.02, y, z0 + bh / 2)), SPINES[(k * 5 + b) % 6])
            )
    return parts


def _nightstand(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """On short legs: a drawer with a knob over an open niche."""
    leg = 0.08
    parts = [_front_body(d, w, h, c, z0=leg), *_legs(d, w, leg, 0.04, shade(c, 0.6), inset=0.02)]
    zd = h - (h - leg) * 0.2
    parts.append(_panel(d, 0, zd, w - 0.04, (h - leg) * 0.32, shade(c, 1.08)))
    parts.append(_knob(d, 0, zd, _detail(c)))
    parts.append(_panel(d, 0, leg + (h - leg) * 0.32, w - 0.06, (h - leg) * 0.5, BLACK))
    return parts


def _wardrobe(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """Full-height double doors with long vertical handles at the centre, under a cornice."""
    plinth, cornice = 0.08, 0.07
    parts: list[Part] = [
        _front_body(d, w, h, c),
        (_box((d, w, cornice), (0, 0, h - cornice / 2)), shade(c, 0.7)),
    ]
    parts.append((_box((d, w * 0.98, plinth), (0, 0, plinth / 2)), shade(c, 0.6)))
    dh = h - plinth - cornice - 0.02
    zc = plinth + 0.01 + dh / 2
    for sy in (-1, 1):
        parts.append(_panel(d, sy * w / 4, zc, w / 2 - 0.03, dh, shade(c, 1.06)))
        parts.append(_bar(d, sy * 0.06, zc + 0.1, 0.55, vertical=True, c=_detail(c)))
    return parts


def _dresser(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """Three rows of drawers (two across) on turned feet, with a mirror frame line on top."""
    foot = 0.08
    parts = [_front_body(d, w, h, c, z0=foot), *_legs(d, w, foot, 0.05, shade(c, 0.6), inset=0.02)]
    parts += _drawer_grid(d, w, foot + 0.02, h - 0.04, 3, 2, c)
    parts.append((_box((d, w, 0.03), (0, 0, h - 0.015)), shade(c, 0.8)))
    return parts


def _cabinet(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A display cabinet: two solid doors below, two glazed doors above (shelves behind)."""
    plinth = 0.1
    parts = [_front_body(d, w, h, c, z0=plinth), *_legs(d, w, plinth, 0.05, shade(c, 0.6))]
    split = plinth + (h - plinth) * 0.45
    for sy in (-1, 1):
        y = sy * w / 4
        parts.append(
            _panel(d, y, (plinth + split) / 2, w / 2 - 0.03, split - plinth - 0.03, shade(c, 1.08))
        )
        parts.append(_knob(d, sy * 0.05, (plinth + split) / 2 + 0.08, _detail(c)))
        parts.append(_panel(d, y, (split + h) / 2, w / 2 - 0.05, h - split - 0.05, GLASS))
    parts.append(
        (_box((0.012, w - 0.02, 0.02), (d / 2 - 0.004, 0, (split + h) / 2)), shade(c, 0.8))
    )
    return parts


def _tv_stand(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A low console on legs: two open compartments either side of a drawer, a player inside."""
    leg = 0.1
    parts = [_front_body(d, w, h, c, z0=leg), *_legs(d, w, leg, 0.04, BLACK, inset=0.03)]
    third = w / 3
    zc = leg + (h - leg) / 2
    for sy in (-1, 1):
        parts.append(_panel(d, sy * third, zc, third - 0.05, h - leg - 0.06, BLACK))
    parts.append(_panel(d, 0, zc, third - 0.03, h - leg - 0.06, shade(c, 1.08)))
    parts.append(_bar(d, 0, zc + 0.05, third * 0.5, vertical=False, c=_detail(c)))
    parts.append((_box((0.012, third * 0.6, 0.06), (d / 2 - 0.004, third, leg + 0.08)), DARK_METAL))
    return parts


def _shoe_rack(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """An open rack: two end frames, slatted shelves and pairs of shoes on them."""
    parts: list[Part] = []
    for sy in (-1, 1):
        parts.append((_box((d, 0.03, h), (0, sy * (w / 2 - 0.015), h / 2)), c))
    n = max(2, int(h / 0.25))
    step = h / n
    for k in range(n):
        z = 0.05 + k * step
        for s in (-1, 0, 1):
            parts.append((_box((0.03, w - 0.06, 0.02), (s * d / 3, 0, z)), shade(c, 0.75)))
        pairs = max(2, int((w - 0.06) / 0.22))
        for p in range(pairs):
            y = -(w - 0.06) / 2 + (p + 0.5) * (w - 0.06) / pairs
            col = shade(SPINES[(k * 3 + p) % 6], 0.55)
            for dy in (-0.045, 0.045):
                parts.append((_box((d * 0.8, 0.07, 0.08), (0, y + dy, z + 0.05)), col))
    return parts


# ----------------------------------------------------------------------------- kitchen, bath


def _counter(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """Base cabinets (a door and a knob per 0.5 m) on a recessed toe kick, a stone worktop."""
    kick, top = 0.1, 0.04
    parts: list[Part] = [
        (_box((d - 0.08, w, kick), (-0.04, 0, kick / 2)), BLACK),
        _front_body(d, w, h - top, c, z0=kick),
        (_box((d, w, top), (0, 0, h - top / 2)), DARK_METAL),
    ]
    n = max(2, int(round(w / 0.5)))
    dw = w / n
    zc = (kick + h - top) / 2
    for k in range(n):
        y = -w / 2 + (k + 0.5) * dw
        parts.append(_panel(d, y, zc - 0.05, dw - 0.03, h - top - kick - 0.16, shade(c, 1.08)))
        parts.append(_panel(d, y, h - top - 0.07, dw - 0.03, 0.1, shade(c, 1.08)))
        parts.append(_bar(d, y, h - top - 0.07, dw * 0.35, vertical=False, c=_detail(c)))
    return parts


def _island(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A free-standing base with a worktop that overhangs its back, two bar stools under it."""
    top, over = 0.04, min(0.35, 0.4 * d)
    bd = d - over
    xb = d / 2 - bd / 2
    parts: list[Part] = [
        (_box((bd, w - 0.1, h - top), (xb, 0, (h - top) / 2)), c),
        (_box((d, w, top), (0, 0, h - top / 2)), DARK_METAL),
    ]
    n = max(2, int(round(w / 0.5)))
    dw = (w - 0.1) / n
    for k in range(n):
        y = -(w - 0.1) / 2 + (k + 0.5) * dw
        parts.append(_panel(d, y, (h - top) / 2, dw - 0.03, h - top - 0.1, shade(c, 1.08)))
        parts.append(_knob(d, y, h - top - 0.12, _detail(c)))
    xs = -d / 2 + over / 2
    for sy in (-1, 1):
        y = sy * w / 4
        parts.append((_cyl(min(0.16, over / 2), 0.05, (xs, y, 0.65), sections=12), BLACK))
        parts.append((_cyl(0.025, 0.63, (xs, y, 0.315)), METAL))
        parts.append((_cyl(0.12, 0.02, (xs, y, 0.01)), METAL))
    return parts


def _refrigerator(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A freezer door over a fridge door, long vertical handles on one side."""
    parts: list[Part] = [_front_body(d, w, h, c)]
    split = h * 0.68
    parts.append(_panel(d, 0, split / 2 + 0.02, w - 0.02, split - 0.03, shade(c, 1.05)))
    parts.append(_panel(d, 0, (split + h) / 2, w - 0.02, h - split - 0.03, shade(c, 1.05)))
    yh = -w / 2 + 0.07
    parts.append(_bar(d, yh, split * 0.7, split * 0.5, vertical=True, c=_detail(c)))
    parts.append(_bar(d, yh, split + 0.12, (h - split) * 0.45, vertical=True, c=_detail(c)))
    parts.append((_box((0.012, w * 0.22, 0.25), (d / 2 - 0.004, w * 0.15, split + 0.22)), BLACK))
    return parts


def _stove(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A black hob with four burners, a control panel with knobs at the back, an oven door with
    a dark window and a handle bar."""
    hob = 0.03
    panel_d, panel_h = 0.08, 0.12
    zt = h - panel_h
    parts: list[Part] = [
        _front_body(d, w, zt - hob, c),
        (_box((d - panel_d, w, hob), (panel_d / 2, 0, zt - hob / 2)), BLACK),
        (
            _box(
                (panel_d, w, panel_h + hob),
                (-d / 2 + panel_d / 2, 0, zt - hob + (panel_h + hob) / 2),
            ),
            c,
        ),
    ]
    rx = (d - panel_d) / 4
    for ix in (-1, 1):
        for iy in (-1, 1):
            ctr = (panel_d / 2 + ix * rx, iy * w / 4, zt + 0.006)
            parts.append((_cyl(min(0.09, w / 7), 0.012, ctr, sections=16), DARK_METAL))
    for k in range(4):
        y = -w / 2 + (k + 0.5) * w / 4
        knob = _cyl(0.022, 0.03, (-d / 2 + panel_d + 0.0, y, zt + panel_h * 0.5), axis="x")
        parts.append((knob, BLACK))
    zo = (zt - hob) * 0.5
    parts.append(_panel(d, 0, zo, w - 0.06, (zt - hob) * 0.62, shade(c, 1.05)))
    parts.append(_panel(d, 0, zo - 0.02, w * 0.6, (zt - hob) * 0.32, BLACK))
    parts.append(_bar(d, 0, zo + (zt - hob) * 0.36, w * 0.7, vertical=False))
    return parts


def _sink(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A vanity (two doors) under a porcelain top with a basin and a chrome tap."""
    zt = h * 0.82
    top = 0.05
    parts: list[Part] = [
        _front_body(d, w, zt - top, c, z0=0.08),
        (_box((d - 0.04, w - 0.04, 0.08), (-0.02, 0, 0.04)), BLACK),
    ]
    for sy in (-1, 1):
        parts.append(
            _panel(
                d, sy * w / 4, (0.08 + zt - top) / 2, w / 2 - 0.03, zt - top - 0.11, shade(c, 1.08)
            )
        )
        parts.append(_knob(d, sy * 0.05, zt - top - 0.08, _detail(c)))
    parts.append((_box((d, w, top), (0, 0, zt - top / 2)), PORCELAIN))
    bw, bd = min(0.45, w * 0.6), d * 0.55
    parts.append((_box((bd, bw, 0.01), (0.03, 0, zt + 0.002)), shade(PORCELAIN, 0.72)))
    parts.append((_box((bd * 0.8, bw * 0.8, 0.011), (0.03, 0, zt + 0.004)), GLASS))
    xt = 0.03 - bd / 2 - 0.05
    parts.append((_cyl(0.02, h - zt, (xt, 0, (zt + h) / 2)), METAL))
    parts.append((_box((0.14, 0.03, 0.03), (xt + 0.07, 0, h - 0.03)), METAL))
    return parts


def _washing_machine(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A round door (chrome ring, dark glass) below a control strip with a dial and a
    detergent drawer."""
    parts: list[Part] = [_front_body(d, w, h, c)]
    strip = 0.14
    parts.append(_panel(d, 0, h - strip / 2, w - 0.02, strip - 0.02, shade(c, 0.85)))
    parts.append(_panel(d, -w / 4, h - strip / 2, w * 0.3, strip * 0.55, shade(c, 1.1)))
    parts.append(
        (_cyl(0.035, 0.02, (d / 2 - 0.01, w / 4, h - strip / 2), axis="x", sections=16), DARK_METAL)
    )
    r = min(w, h - strip) * 0.33
    zc = (h - strip) * 0.5
    parts.append((_cyl(r, 0.012, (d / 2 - 0.014, 0, zc), sections=24, axis="x"), METAL))
    parts.append((_cyl(r * 0.75, 0.012, (d / 2 - 0.006, 0, zc), sections=24, axis="x"), GLASS))
    return parts


def _tub(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """Version 1's tub (base and four walls) with a tap at its head end."""
    wall = 0.08
    tap = _cyl(0.02, 0.12, (-d / 2 + wall / 2, w / 2 - 0.25, h - 0.06), sections=8)
    return [*_parts_v1("tub", d, w, h, c), (tap, METAL)]


def _toilet(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    return [
        (_box((0.2, w, h), (-d / 2 + 0.1, 0, h / 2)), c),
        (_box((0.22, w + 0.0, 0.03), (-d / 2 + 0.11, 0, h - 0.015)), shade(c, 0.85)),
        (_cyl(min(w, d - 0.2) / 2, 0.42, (0.1, 0, 0.21)), shade(c, 1.25)),
        (_cyl(min(w, d - 0.2) / 2 * 0.7, 0.01, (0.1, 0, 0.425)), GLASS),
    ]


def _piano(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """An upright piano: a tall case at the back, a keyboard (white keys, black keys) in front
    at 0.72 m, cheek blocks at both ends, a music desk and the legs under the keyboard."""
    case_d = d * 0.55
    xc = -d / 2 + case_d / 2
    kz = 0.72
    parts: list[Part] = [
        (_box((case_d, w, h), (xc, 0, h / 2)), c),
        (_box((d - case_d, w, 0.06), (xc + case_d / 2 + (d - case_d) / 2, 0, kz - 0.03)), c),
    ]
    kd = d - case_d - 0.05
    xk = -d / 2 + case_d + kd / 2
    parts.append((_box((kd, w - 0.12, 0.02), (xk, 0, kz + 0.01)), PORCELAIN))
    n_oct = max(1, int((w - 0.12) / 0.165))
    for o in range(n_oct):
        y0 = -(w - 0.12) / 2 + o * 0.165
        for k in (0.02, 0.045, 0.095, 0.118, 0.141):
            parts.append(
                (_box((kd * 0.6, 0.012, 0.018), (xk - kd * 0.2, y0 + k, kz + 0.028)), BLACK)
            )
    for sy in (-1, 1):
        parts.append((_box((d - case_d, 0.06, 0.12), (xk, sy * (w / 2 - 0.03), kz + 0.03)), c))
        parts.append(
            (
                _box(
                    (0.05, 0.05, kz - 0.06), (d / 2 - 0.025, sy * (w / 2 - 0.03), (kz - 0.06) / 2)
                ),
                c,
            )
        )
    parts.append(
        (_box((0.012, w * 0.5, 0.22), (-d / 2 + case_d + 0.006, 0, kz + 0.3)), shade(c, 0.7))
    )
    parts.append(
        (_box((0.012, w - 0.2, kz * 0.55), (-d / 2 + case_d + 0.006, 0, kz * 0.45)), shade(c, 0.85))
    )
    return parts


# ----------------------------------------------------------------------------- the rest


def _plant(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    pot_h = 0.3 * h
    r = min(d, w) / 2
    leaves = trimesh.creation.icosphere(subdivisions=1, radius=min(r, 0.35 * h))
    return [
        (_cyl(r * 0.6, pot_h, (0, 0, pot_h / 2)), np.array([170, 90, 50], np.uint8)),
        (leaves.apply_translation((0, 0, pot_h + (h - pot_h) / 2)), c),
    ]


def _lamp(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    r = min(d, w) / 2
    dark = shade(c, 0.6)
    shade_cone = trimesh.creation.cone(radius=r, height=0.3, sections=12)
    return [
        (_cyl(r * 0.6, 0.04, (0, 0, 0.02)), dark),
        (_cyl(0.02, h - 0.3, (0, 0, (h - 0.3) / 2)), dark),
        (shade_cone.apply_translation((0, 0, h - 0.3)), c),
    ]


def _trash_can(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A bin with a domed lid rim and a foot pedal."""
    r = min(d, w) / 2
    return [
        (_cyl(r * 0.95, h - 0.04, (0, 0, (h - 0.04) / 2), sections=16), c),
        (_cyl(r, 0.04, (0, 0, h - 0.02), sections=16), shade(c, 0.7)),
        (_box((0.05, 0.08, 0.02), (r * 0.9 - 0.025, 0, 0.03)), DARK_METAL),
    ]


def _cylinder(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    return [(_cyl(min(d, w) / 2, h, (0, 0, h / 2)), c)]


def _tv(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    return [
        (_box((0.06, w, h * 0.8), (0, 0, h * 0.2 + h * 0.4)), np.array([20, 20, 25], np.uint8)),
        (_box((0.012, w * 0.96, h * 0.74), (0.03, 0, h * 0.6)), GLASS),
        (_box((d, 0.3, h * 0.2), (0, 0, h * 0.1)), c),
    ]


def _box_shape(d: float, w: float, h: float, c: np.ndarray) -> list[Part]:
    """A plain box with a lighter front panel (for catalogs that name no builder of their own)."""
    return [
        (_box((d, w, h), (0, 0, h / 2)), c),
        (_box((0.01, w * 0.9, h * 0.8), (d / 2 + 0.005, 0, h * 0.5)), shade(c, 1.25)),
    ]


_BUILDERS: dict[str, Callable[[float, float, float, np.ndarray], list[Part]]] = {
    "box": _box_shape,
    "table": _table,
    "coffee_table": _coffee_table,
    "side_table": _side_table,
    "desk": _desk,
    "bench": _bench,
    "chair": _chair,
    "office_chair": _office_chair,
    "sofa": _sofa,
    "bed": _bed,
    "shelf": _shelf,
    "nightstand": _nightstand,
    "wardrobe": _wardrobe,
    "dresser": _dresser,
    "cabinet": _cabinet,
    "tv_stand": _tv_stand,
    "shoe_rack": _shoe_rack,
    "counter": _counter,
    "island": _island,
    "refrigerator": _refrigerator,
    "stove": _stove,
    "sink": _sink,
    "washing_machine": _washing_machine,
    "tub": _tub,
    "toilet": _toilet,
    "piano": _piano,
    "plant": _plant,
    "lamp": _lamp,
    "trash_can": _trash_can,
    "cylinder": _cylinder,
    "tv": _tv,
}
FURNITURE_SHAPES: tuple[str, ...] = tuple(_BUILDERS)


MESH_VERSIONS = (1, 2)
# version 1 built every shape that version 2 added with one of its own generic shapes
_V1_SHAPES = {
    **{s: "box" for s in ("nightstand", "wardrobe", "dresser", "cabinet", "tv_stand")},
    **{s: "box" for s in ("shoe_rack", "counter", "island", "refrigerator", "stove")},
    **{s: "box" for s in ("sink", "washing_machine", "piano")},
    **{s: "table" for s in ("coffee_table", "side_table", "desk", "bench")},
    "office_chair": "chair",
    "trash_can": "cylinder",
}


def furniture_parts(
    shape: str, d: float, w: float, h: float, rgb: Any, version: int = 2
) -> list[Part]:
    """Parts of one object of catalog shape ``shape`` and size ``(d, w, h)`` (depth along its
    facing direction, width, height; metres) in its local frame, each with an RGB colour.

    ``version`` is the house spec's ``mesh_version``: 2 (the default) builds each category's
    own furniture, 1 the generic boxes of the first version (for data made against it).

    Raises:
        ValueError: ``shape`` is not one of :data:`FURNITURE_SHAPES`, or ``version`` is not
            one of :data:`MESH_VERSIONS`.
    """
    checks.one_of("shape", shape, FURNITURE_SHAPES)
    checks.one_of("version", version, MESH_VERSIONS)
    c = np.asarray(rgb, np.uint8)[:3]
    if version == 1:
        return _parts_v1(_V1_SHAPES.get(shape, shape), float(d), float(w), float(h), c)
    return _BUILDERS[shape](float(d), float(w), float(h), c)


def _parts_v1(shape: str, d: float, w: float, h: float, rgb: Any) -> list[Part]:
    """The meshes of ``MESH_VERSION`` 1 (kept verbatim so that data made against them, such as
    the shipped val_unseen episodes, rebuild the same worlds): boxes with a lighter front
    panel for every cabinet-like category, one table, chair and sofa for all."""
    c = np.asarray(rgb, np.uint8)
    dark, light = shade(c, 0.6), shade(c, 1.25)
    if shape == "table":
        top = 0.04
        leg = min(0.06, 0.2 * min(d, w))
        parts = [(_box((d, w, top), (0, 0, h - top / 2)), c)]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    (
                        _box(
                            (leg, leg, h - top),
                            (sx * (d - leg) / 2, sy * (w - leg) / 2, (h - top) / 2),
                        ),
                        dark,
                    )
                )
        return parts
    if shape == "chair":
        seat = 0.45
        leg = 0.04
        parts = [
            (_box((d, w, 0.05), (0, 0, seat)), c),
            (_box((0.05, w, h - seat), (-d / 2 + 0.025, 0, (seat + h) / 2)), c),
        ]
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(
                    (
                        _box((leg, leg, seat), (sx * (d - leg) / 2, sy * (w - leg) / 2, seat / 2)),
                        dark,
                    )
                )
        return parts
    if shape == "sofa":
        base = 0.42
        arm = min(0.15, 0.15 * w)
        return [
            (_box((d, w, base), (0, 0, base / 2)), c),
            (_box((0.2, w, h - base), (-d / 2 + 0.1, 0, (base + h) / 2)), dark),
            (_box((d, arm, 0.2), (0, w / 2 - arm / 2, base + 0.1)), dark),
            (_box((d, arm, 0.2), (0, -w / 2 + arm / 2, base + 0.1)), dark),
        ]
    if shape == "bed":
        frame = 0.3
        return [
            (_box((d, w, frame), (0, 0, frame / 2)), shade((120, 75, 40), 1.0)),
            (_box((d - 0.1, w - 0.06, h - frame), (0.05, 0, (frame + h) / 2)), c),
            (_box((0.08, w, 1.0), (-d / 2 + 0.04, 0, 0.5)), shade((120, 75, 40), 0.8)),
            (_box((0.35, w * 0.7, 0.1), (-d / 2 + 0.3, 0, h + 0.05)), shade((235, 235, 230), 1.0)),
        ]
    if shape == "shelf":
        parts = [
            (_box((d, 0.03, h), (0, w / 2 - 0.015, h / 2)), c),
            (_box((d, 0.03, h), (0, -w / 2 + 0.015, h / 2)), c),
            (_box((0.02, w, h), (-d / 2 + 0.01, 0, h / 2)), dark),
        ]
        n = max(3, int(h / 0.4))
        for k in range(n + 1):
            z = min(h - 0.015, 0.015 + k * (h - 0.03) / n)
            parts.append((_box((d, w, 0.03), (0, 0, z)), c))
        return parts
    if shape == "tub":
        wall = 0.08
        return [
            (_box((d, w, 0.1), (0, 0, 0.05)), c),
            (_box((wall, w, h), (d / 2 - wall / 2, 0, h / 2)), c),
            (_box((wall, w, h), (-d / 2 + wall / 2, 0, h / 2)), c),
            (_box((d, wall, h), (0, w / 2 - wall / 2, h / 2)), light),
            (_box((d, wall, h), (0, -w / 2 + wall / 2, h / 2)), light),
        ]
    if shape == "toilet":
        return [
            (_box((0.2, w, h), (-d / 2 + 0.1, 0, h / 2)), c),
            (_cyl(min(w, d - 0.2) / 2, 0.42, (0.1, 0, 0.21)), light),
        ]
    if shape == "plant":
        pot_h = 0.3 * h
        r = min(d, w) / 2
        return [
            (_cyl(r * 0.6, pot_h, (0, 0, pot_h / 2)), shade((170, 90, 50), 1.0)),
            (
                trimesh.creation.icosphere(
                    subdivisions=1, radius=min(r, 0.35 * h)
                ).apply_translation((0, 0, pot_h + (h - pot_h) / 2)),
                c,
            ),
        ]
    if shape == "lamp":
        r = min(d, w) / 2
        return [
            (_cyl(r * 0.6, 0.04, (0, 0, 0.02)), dark),
            (_cyl(0.02, h - 0.3, (0, 0, (h - 0.3) / 2)), dark),
            (
                trimesh.creation.cone(radius=r, height=0.3, sections=12).apply_translation(
                    (0, 0, h - 0.3)
                ),
                c,
            ),
        ]
    if shape == "cylinder":
        return [(_cyl(min(d, w) / 2, h, (0, 0, h / 2)), c)]
    if shape == "tv":
        return [
            (_box((0.06, w, h * 0.8), (0, 0, h * 0.2 + h * 0.4)), shade((20, 20, 25), 1.0)),
            (_box((d, 0.3, h * 0.2), (0, 0, h * 0.1)), c),
        ]
    # box
    return [
        (_box((d, w, h), (0, 0, h / 2)), c),
        (_box((0.01, w * 0.9, h * 0.8), (d / 2 + 0.005, 0, h * 0.5)), light),
    ]
