"""The layout of a procedural house: rooms, doorways, walls, furniture placement, validation.

A house is a rectangle split into 2-8 axis-aligned rooms (binary space partition), with 0.9 m
doorways along a random spanning tree of adjacent rooms (plus a few extra doors) and furniture
from the catalog placed without overlap, inside its room, clear of every doorway, and such that
all doorways stay connected for the agent (:func:`generate_house`). Also holds the wall pieces
with the doorways cut out (shared with the mesh, :mod:`hnr_taichi.world.house_mesh`) and
:func:`validate_spec`.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from scipy import ndimage

from hnr_taichi import checks
from hnr_taichi.world.catalog import ROOM_TYPES, Catalog, Category, load_catalog
from hnr_taichi.world.furniture import MESH_VERSIONS
from hnr_taichi.world.house_spec import (
    DOOR_CLEARANCE,
    DOOR_WIDTH,
    MIN_ROOM_SIDE,
    Door,
    HouseObject,
    HouseSpec,
    Room,
    _polys_overlap,
    _r,
    _rect,
    point_in_polygon,
)

__all__ = [
    "generate_house",
    "validate_spec",
]

logger = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- layout


def _split_rooms(rng: np.random.Generator, n_rooms: int) -> list[np.ndarray]:
    """Rectangles ``[x0, y0, x1, y1]`` tiling a house footprint, by binary space partition."""
    for _attempt in range(100):
        area = n_rooms * float(rng.uniform(11.0, 17.0))
        aspect = float(rng.uniform(1.0, 1.7))
        w = round(math.sqrt(area * aspect), 1)
        h = round(area / w, 1)
        rects = [np.array([0.0, 0.0, w, h])]
        ok = True
        while len(rects) < n_rooms:
            order = np.argsort([-(r[2] - r[0]) * (r[3] - r[1]) for r in rects], kind="stable")
            for idx in order:
                r = rects[idx]
                dx, dy = r[2] - r[0], r[3] - r[1]
                axis = 0 if dx >= dy else 1
                length = dx if axis == 0 else dy
                if length >= 2 * MIN_ROOM_SIDE:
                    lo = max(MIN_ROOM_SIDE, 0.38 * length)
                    hi = min(length - MIN_ROOM_SIDE, 0.62 * length)
                    cut = round(float(rng.uniform(lo, hi)), 1)
                    a, b = r.copy(), r.copy()
                    a[2 + axis] = r[axis] + cut
                    b[axis] = r[axis] + cut
                    rects[idx : idx + 1] = [a, b]
                    break
            else:
                ok = False
                break
        if ok:
            return rects
    raise RuntimeError("generate_house: could not partition a footprint")  # pragma: no cover


def _shared_edges(
    rects: list[np.ndarray], min_len: float
) -> list[tuple[int, int, str, float, float, float]]:
    """Pairs of rooms sharing a wall segment: ``(a, b, axis, line, lo, hi)``; ``axis`` is the
    wall's direction ('y' = a wall at x = line running along y)."""
    out = []
    for i, a in enumerate(rects):
        for j in range(i + 1, len(rects)):
            b = rects[j]
            for k, axis in ((0, "y"), (1, "x")):
                o = 1 - k
                if abs(a[2 + k] - b[k]) < 1e-6 or abs(b[2 + k] - a[k]) < 1e-6:
                    line = a[2 + k] if abs(a[2 + k] - b[k]) < 1e-6 else a[k]
                    lo, hi = max(a[o], b[o]), min(a[2 + o], b[2 + o])
                    if hi - lo >= min_len:
                        out.append((i, j, axis, float(line), float(lo), float(hi)))
    return out


def _place_doors(rng: np.random.Generator, rects: list[np.ndarray]) -> list[Door]:
    edges = _shared_edges(rects, DOOR_WIDTH + 0.8)
    order = rng.permutation(len(edges))
    parent = list(range(len(rects)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    for e in order:
        a, b = edges[e][0], edges[e][1]
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append(e)
        elif rng.random() < 0.2:
            chosen.append(e)
    if len({find(i) for i in range(len(rects))}) != 1:
        raise RuntimeError("rooms are not connected")  # pragma: no cover (BSP tiles connect)
    doors = []
    for e in sorted(chosen):
        a, b, axis, line, lo, hi = edges[e]
        m = 0.4 + DOOR_WIDTH / 2
        t = _r(rng.uniform(lo + m, hi - m))
        centre = [line, t] if axis == "y" else [t, line]
        doors.append(
            Door(
                id=len(doors),
                rooms=[a, b],
                centre=[_r(c) for c in centre],
                width=DOOR_WIDTH,
                axis=axis,
            )
        )
    return doors


def _door_zone(door: Door, pad: float = 0.15) -> np.ndarray:
    """Keep-out rectangle ``[4, 2]`` across a doorway, ``DOOR_CLEARANCE`` deep on both sides."""
    cx, cy = door.centre
    hw = door.width / 2 + pad
    if door.axis == "y":
        return _rect(cx - DOOR_CLEARANCE, cy - hw, cx + DOOR_CLEARANCE, cy + hw)
    return _rect(cx - hw, cy - DOOR_CLEARANCE, cx + hw, cy + DOOR_CLEARANCE)


# ----------------------------------------------------------------------------- walls


def _wall_pieces(spec: HouseSpec) -> list[tuple[str, float, float, float]]:
    """Wall boxes as ``(axis, line, lo, hi)`` with doorways cut out, split at room corners so
    every piece borders at most one room on each side."""
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    for room in spec.rooms:
        x0, y0 = room.bounds[0]
        x1, y1 = room.bounds[1]
        for axis, line, lo, hi in (
            ("x", y0, x0, x1),
            ("x", y1, x0, x1),
            ("y", x0, y0, y1),
            ("y", x1, y0, y1),
        ):
            lines.setdefault((axis, round(float(line), 6)), []).append((float(lo), float(hi)))
    pieces = []
    for (axis, line), intervals in sorted(lines.items()):
        cuts = sorted({v for iv in intervals for v in iv})
        doors = [
            (d.centre[1] if axis == "y" else d.centre[0], d.width)
            for d in spec.doors
            if d.axis == axis and abs((d.centre[0] if axis == "y" else d.centre[1]) - line) < 1e-6
        ]
        for c, w in doors:
            cuts += [c - w / 2, c + w / 2]
        cuts = sorted(set(round(v, 6) for v in cuts))
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=False):
            mid = 0.5 * (lo + hi)
            covered = any(a - 1e-6 <= mid <= b + 1e-6 for a, b in intervals)
            in_door = any(abs(mid - c) < w / 2 for c, w in doors)
            if covered and not in_door and hi - lo > 1e-6:
                pieces.append((axis, line, lo, hi))
    return pieces


# ----------------------------------------------------------------------------- validation


def validate_spec(spec: HouseSpec, catalog: Catalog | None = None) -> None:
    """Check a spec against the catalog and the house rules.

    Raises ValueError naming the offending room / door / object when: a room type is unknown,
    a category is not in the catalog, a colour is not one of the category's choices, a size is
    out of the category's range (1 mm tolerance), a category is placed in a room type it does not
    belong in, an object's footprint leaves its room, two objects overlap, or an object blocks a
    doorway.
    """
    if not isinstance(spec, HouseSpec):
        raise TypeError(f"spec: expected a HouseSpec, got {type(spec).__name__}")
    catalog = catalog or load_catalog()
    checks.one_of("spec.mesh_version", spec.mesh_version, MESH_VERSIONS)
    if not (2 <= len(spec.rooms) <= 8):
        raise ValueError(f"spec.rooms: expected 2 to 8 rooms, got {len(spec.rooms)}")
    rooms = {}
    for r in spec.rooms:
        checks.one_of(f"spec.rooms[{r.id}].type", r.type, ROOM_TYPES)
        p = np.asarray(r.polygon, float)
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.isfinite(p).all():
            raise ValueError(
                f"spec.rooms[{r.id}].polygon: expected [n >= 3, 2] finite, got {p.shape}"
            )
        rooms[r.id] = r
    for d in spec.doors:
        if len(d.rooms) != 2 or any(x not in rooms for x in d.rooms):
            raise ValueError(f"spec.doors[{d.id}].rooms: expected two room ids, got {d.rooms}")
        checks.one_of(f"spec.doors[{d.id}].axis", d.axis, ("x", "y"))
    zones = [_door_zone(d, pad=0.0) for d in spec.doors]
    prints = []
    tol = 1e-3
    for o in spec.objects:
        where = f"spec.objects[{o.id}] ({o.category})"
        cat = catalog.categories.get(o.category)
        if cat is None:
            raise ValueError(f"{where}.category: expected a catalog category, got {o.category!r}")
        checks.one_of(f"{where}.colour", o.colour, cat.colours)
        if o.room not in rooms:
            raise ValueError(f"{where}.room: expected a room id, got {o.room}")
        rtype = rooms[o.room].type
        if rtype not in cat.rooms:
            raise ValueError(f"{where}: category allowed in {cat.rooms}, placed in a {rtype!r}")
        size = np.asarray(o.size, float)
        if (
            size.shape != (3,)
            or (size < np.asarray(cat.size_min) - tol).any()
            or (size > np.asarray(cat.size_max) + tol).any()
        ):
            raise ValueError(
                f"{where}.size: expected between {list(cat.size_min)} and {list(cat.size_max)}, "
                f"got {o.size}"
            )
        if not np.isfinite(np.asarray(o.position, float)).all() or not math.isfinite(o.yaw):
            raise ValueError(
                f"{where}.position/yaw: expected finite values, got {o.position}, {o.yaw}"
            )
        fp = o.footprint()
        rb = rooms[o.room].bounds
        half_t = spec.wall_thickness / 2
        if (fp < rb[0] + half_t - tol).any() or (fp > rb[1] - half_t + tol).any():
            raise ValueError(
                f"{where}.position: footprint leaves room {o.room}: {fp.round(3).tolist()}"
            )
        for z, d in zip(zones, spec.doors, strict=True):
            if _polys_overlap(fp, z):
                raise ValueError(f"{where}.position: blocks door {d.id} at {d.centre}")
        for other_id, other in prints:
            if _polys_overlap(fp, other):
                raise ValueError(f"{where}.position: overlaps object {other_id}")
        prints.append((o.id, fp))


# ----------------------------------------------------------------------------- generation


class _Raster:
    """Blocked-cell raster of a house plan for the connectivity check during placement."""

    def __init__(self, spec: HouseSpec, cell: float = 0.05, agent_radius: float = 0.1):
        b = spec.bounds
        self.origin = b[0] - 0.2
        self.cell = cell
        n = np.ceil((b[1] - b[0] + 0.4) / cell).astype(int)
        xs = self.origin[0] + (np.arange(n[0]) + 0.5) * cell
        ys = self.origin[1] + (np.arange(n[1]) + 0.5) * cell
        self.gx, self.gy = np.meshgrid(xs, ys, indexing="ij")
        self.pts = np.stack([self.gx.ravel(), self.gy.ravel()], 1)
        inside = (spec.room_at(self.pts) >= 0).reshape(n)
        self.blocked = ~inside
        ht = spec.wall_thickness / 2
        for axis, line, lo, hi in _wall_pieces(spec):
            if axis == "x":
                self._fill(_rect(lo - ht, line - ht, hi + ht, line + ht))
            else:
                self._fill(_rect(line - ht, lo - ht, line + ht, hi + ht))
        self.r_cells = (agent_radius + 0.05) / cell
        self.door_cells = [self._cell(d.centre) for d in spec.doors]

    def _cell(self, xy: Any) -> tuple[int, int]:
        ij = np.floor((np.asarray(xy, float) - self.origin) / self.cell).astype(int)
        return int(ij[0]), int(ij[1])

    def _mask(self, poly: np.ndarray) -> np.ndarray:
        lo, hi = poly.min(0), poly.max(0)
        sel = (
            (self.pts[:, 0] >= lo[0])
            & (self.pts[:, 0] <= hi[0])
            & (self.pts[:, 1] >= lo[1])
            & (self.pts[:, 1] <= hi[1])
        )
        m = np.zeros(len(self.pts), bool)
        idx = np.nonzero(sel)[0]
        if len(idx):
            m[idx] = point_in_polygon(self.pts[idx], poly)
        return m.reshape(self.blocked.shape)

    def _fill(self, poly: np.ndarray) -> None:
        self.blocked |= self._mask(poly)

    def connected_with(self, poly: np.ndarray) -> bool:
        """Would all doorways stay mutually reachable with ``poly`` blocked too?"""
        blocked = self.blocked | self._mask(poly)
        free = ndimage.distance_transform_edt(~blocked) > self.r_cells
        labels, _ = ndimage.label(free, structure=np.ones((3, 3), bool))
        ids = {int(labels[c]) for c in self.door_cells}
        return len(ids) <= 1 and 0 not in ids


def _assign_types(rng: np.random.Generator, rects: list[np.ndarray]) -> list[str]:
    n = len(rects)
    areas = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in rects])
    types = [""] * n
    order = list(np.argsort(-areas, kind="stable"))
    types[order[0]] = "living room"
    rest = ["kitchen", "bedroom", "bathroom", "office", "dining room", "hallway"]
    rest = [rest[i] for i in rng.permutation(len(rest))]
    # the smallest room is the bathroom when there is one
    if "bathroom" in rest[: n - 1] and n > 2:
        types[order[-1]] = "bathroom"
        rest.remove("bathroom")
        order = order[:-1]
    for k, idx in enumerate(order[1:]):
        types[idx] = rest[k] if k < len(rest) else "bedroom"
    return types


class _NoRoom(Exception):
    """The object does not fit in the room along some axis."""


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    # checked before drawing, so every numpy version consumes the same random numbers
    if hi < lo:
        raise _NoRoom
    return float(rng.uniform(lo, hi))


def _sample_object(
    rng: np.random.Generator, cat: Category, room: Room, t: float
) -> tuple[list[float], float, list[float], str]:
    """Random size, colour and pose of a ``cat`` object in ``room`` (walls ``t`` thick).

    Raises _NoRoom when the sampled size does not fit the room.
    """
    size = [_r(rng.uniform(a, b)) for a, b in zip(cat.size_min, cat.size_max, strict=True)]
    colour = str(cat.colours[int(rng.integers(len(cat.colours)))])
    (x0, y0), (x1, y1) = room.bounds
    m = t / 2 + 0.03
    d, w, _ = size
    if cat.placement == "wall":
        side = int(rng.integers(4))
        if side == 0:  # wall at x0, facing +x
            yaw, x, y = 0.0, x0 + m + d / 2, _uniform(rng, y0 + m + w / 2, y1 - m - w / 2)
        elif side == 1:  # wall at x1, facing -x
            yaw, x, y = math.pi, x1 - m - d / 2, _uniform(rng, y0 + m + w / 2, y1 - m - w / 2)
        elif side == 2:  # wall at y0, facing +y
            yaw, x, y = math.pi / 2, _uniform(rng, x0 + m + w / 2, x1 - m - w / 2), y0 + m + d / 2
        else:  # wall at y1, facing -y
            yaw, x, y = -math.pi / 2, _uniform(rng, x0 + m + w / 2, x1 - m - w / 2), y1 - m - d / 2
    else:
        yaw = float(rng.integers(4)) * math.pi / 2 + float(rng.uniform(-0.3, 0.3))
        r = 0.5 * math.hypot(d, w)
        x = _uniform(rng, x0 + m + r, x1 - m - r)
        y = _uniform(rng, y0 + m + r, y1 - m - r)
    return [_r(x), _r(y), 0.0], _r(yaw), size, colour


def generate_house(
    seed: int, n_rooms: int = 4, catalog: Catalog | None = None, max_objects_per_room: int = 6
) -> HouseSpec:
    """Generate a house spec from ``seed`` (same seed and arguments, same house).

    Args:
        seed: any int, fed to ``numpy.random.default_rng``.
        n_rooms: number of rooms, 2 to 8.
        catalog: furniture catalog (default ``assets/catalog.json``).
        max_objects_per_room: upper bound on furniture per room.
    """
    seed = checks.integer("seed", seed)
    n_rooms = checks.integer("n_rooms", n_rooms, minimum=2, maximum=8)
    catalog = catalog or load_catalog()
    rng = np.random.default_rng(int(seed))
    rects = _split_rooms(rng, int(n_rooms))
    types = _assign_types(rng, rects)
    rooms = []
    for i, (r, rt) in enumerate(zip(rects, types, strict=True)):
        choices = catalog.room_types.get(rt, {})
        floor = choices.get("floor") or [[170, 150, 120]]
        wall = choices.get("wall") or [[230, 225, 215]]
        rooms.append(
            Room(
                id=i,
                type=rt,
                polygon=[[_r(x), _r(y)] for x, y in _rect(*r)],
                floor_colour=[int(v) for v in floor[int(rng.integers(len(floor)))]],
                wall_colour=[int(v) for v in wall[int(rng.integers(len(wall)))]],
            )
        )
    doors = _place_doors(rng, rects)
    spec = HouseSpec(seed=int(seed), rooms=rooms, doors=doors, objects=[])
    raster = _Raster(spec)
    zones = [_door_zone(d) for d in doors]
    prints: list[np.ndarray] = []
    for room in rooms:
        allowed = catalog.for_room(room.type)
        if not allowed:
            continue
        target = int(np.clip(round(room.area / 3.5), 2, max_objects_per_room))
        placed = 0
        for _attempt in range(12 * target):
            if placed >= target:
                break
            cat = allowed[int(rng.integers(len(allowed)))]
            try:
                pos, yaw, size, colour = _sample_object(rng, cat, room, spec.wall_thickness)
            except _NoRoom:
                continue
            probe = HouseObject(
                id=len(spec.objects),
                category=cat.name,
                colour=colour,
                rgb=list(catalog.colours[colour]),
                room=room.id,
                position=pos,
                yaw=yaw,
                size=size,
            )
            fp = probe.footprint()
            (x0, y0), (x1, y1) = room.bounds
            ht = spec.wall_thickness / 2
            if (fp < (x0 + ht, y0 + ht)).any() or (fp > (x1 - ht, y1 - ht)).any():
                continue
            if any(_polys_overlap(fp, z) for z in zones):
                continue
            padded = probe.footprint(pad=0.05)
            if any(_polys_overlap(padded, p) for p in prints):
                continue
            if not raster.connected_with(padded):
                continue
            spec.objects.append(probe)
            prints.append(padded)
            raster._fill(padded)
            placed += 1
    validate_spec(spec, catalog)
    logger.debug(
        "house seed %d: %d rooms, %d doors, %d objects",
        seed,
        len(rooms),
        len(doors),
        len(spec.objects),
    )
    return spec
