"""The feature atlas: what training consumes, rendered and CLIP-encoded once per house.

Training reads features, evaluation renders them (DESIGN.md, "Scale"). An atlas entry holds, for
one house, the CLIP features of the views at a *lattice* of navigable floor points times
``n_headings`` view directions, so that HNR pre-training and policy training can snap a pose to
the lattice and read its panorama instead of rendering and encoding it. Evaluation never reads
the atlas: it runs the real agent, renderer and controller live. HNR's own predictions depend on
the episode's history, so they are never cached.

Lattice and headings
    The floor is cut into ``spacing`` x ``spacing`` squares (square ``(i, j)`` covers x in
    ``[i s, (i + 1) s)``, y likewise); each square with navigable floor has one lattice point:
    its centre ``((i + 1/2) s, (j + 1/2) s)`` when that is navigable (the half offset keeps the
    centres off the walls of the generated houses, which lie on a 0.1 m grid), else the
    navigable point of the square nearest its centre, so corridors, doorways and the floor beside
    furniture are covered too. View direction ``j`` of a point looks at yaw
    ``j * 360 / n_headings`` deg (counter-clockwise from +x, camera 1.25 m above the floor, HFOV
    90 deg). With the default 24 directions (15 deg, the agent's turn) the panorama at heading
    index ``h`` is the 12 views at directions ``(h + 2 k) mod 24``, ``k = 0..11``: view ``k``
    looks at ``heading + k * 30`` deg, as everywhere in the project, and nothing is stored twice.
    :meth:`HouseAtlas.snap` maps any pose to its lattice point and heading index (preferring the
    nearest point in line of sight, so a pose is not snapped through a wall) and reports the
    position and heading error.

What is stored (``AtlasConfig.stores``) and why; ``n = n_points``, ``H = n_headings``, CLIP grid
``gh x gw`` (7 x 7 for the shipped CLIP), ``D`` its width, views rendered at ``resolution``:

``embedding`` ``[n, H, D]``
    the pooled CLIP view embedding (``ClipEncoder.encode_views(...).embedding``): the policy's
    visited-node and ground-truth-lookahead features, HNR's ``L_view`` target.
``grid`` ``[n, H, gh, gw, D]``
    the CLIP grid features (patch tokens -> ln_post -> proj), what the feature cloud is lifted
    from (``lift_features`` in pre-training and ``lift_observation`` in the agent).
``depth`` ``[n, H, gh, gw]`` float32
    exactly the depth the feature cloud is lifted with: the median of the valid pixels of each
    grid cell's block of the rendered z-depth (``geometry.downsize_depth(depth, gh, gw)``, the
    default of ``lift_features``), 0 = no return. A cloud lifted from atlas views equals one
    lifted live (:meth:`HouseAtlas.feature_cloud`).
``rgb_points`` ``rgb_points [n, H, p, p, 3]`` uint8 and ``rgb_points_depth [n, H, p, p]`` float32
    every ``stride``-th pixel (``stride = max(1, resolution // rgb_points_per_side)``, 8 at
    224 px: 28 x 28 per view) of the RGB and z-depth: the points of HNR's RGB-D branch
    (``RGBPointCloud.from_views``, :meth:`HouseAtlas.rgb_cloud`).
``rgbd`` ``rgbd_rgb [n, H, r, r, 3]`` and ``rgbd_depth [n, H, r, r]`` float32
    HNR pre-training's ``L_rgbd`` targets of a future view at ``r = rgbd_resolution``: the
    area-averaged RGB in [0, 1] and the median region depth.
``regions`` ``[n, H, gh * gw, D]`` (off by default)
    CLIP embeddings of crops of the grid cells (``crop_embeddings``), pre-training's region
    targets. Each costs a full CLIP forward pass (49 per view), so this multiplies the build
    time by about 25; ask for it when pre-training reads its region targets from the atlas.
``view_depth`` ``[n, H, resolution, resolution]`` float16 (off by default)
    the rendered z-depth of every view at full resolution: what the waypoint predictor reads
    (policy training gets its candidates, and ground-truth lookahead its lookahead nodes, from
    the same predictor as evaluation). float16 keeps it to ``2 r^2`` bytes a view (4 mm at
    10 m, far below the predictor's 0.25 m distance bins).

Features (``embedding``, ``grid``, ``rgbd_rgb``, ``regions``) are stored as ``dtype`` (float16
by default), the depths that place points as float32 (float16 would move a point at 10 m by up
to 4 mm), ``view_depth`` as float16, RGB as uint8. Every house is built with one torch thread,
one raycasting thread and CLIP batches of 48 views, so an entry's bytes do not depend on how
many workers built it.

Views are rendered at ``resolution`` (224 px, the CLIP input); policy training that renders at
another resolution (``PolicyTrainConfig.resolution`` is 112) and resizes for CLIP gets slightly
different features than the atlas holds.

On disk (``out_dir/<house key>/``): one ``.npy`` file per array (memory-mapped by the reader)
and ``manifest.json``, written last: the provenance (the house's identity and content digest,
the CLIP's SHA-256, the atlas settings), the SHA-256, shape and dtype of every array, versions,
git revision and build time. Every file is written atomically (``hnr_taichi.files``). An entry
without a manifest (a killed build), with a checksum that does not match (corruption) or with
provenance other than what is asked (house, CLIP or settings changed) is never used: the
builder rebuilds it with a warning (or refuses, ``on_stale="refuse"``), the reader raises
:class:`AtlasEntryError` naming both what the entry records and what was asked.

Example::

    cfg = AtlasConfig(clip="synthetic_v2", spacing=0.5)
    build_atlas([AtlasHouse(seed=s, n_rooms=4) for s in range(2000, 2008)], cfg, "runs/atlas",
                workers=2)
    atlas = HouseAtlas.open("runs/atlas", AtlasHouse(seed=2000, n_rooms=4), cfg)
    snap = atlas.snap(position, heading)            # index, heading_index, errors
    pano = atlas.panorama(snap.index, snap.heading_index)
    pano.embedding.shape, pano.grid.shape           # [12, 512], [12, 7, 7, 512]
    cloud = atlas.feature_cloud(snap.index, snap.heading_index, step=0)
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fcntl
import hashlib
import io
import json
import logging
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from hnr_taichi import checks, geometry
from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud, lift_features
from hnr_taichi.files import atomic_open, atomic_write_json, file_sha256, remove_stale_temporaries
from hnr_taichi.provenance import git_revision, read_versions

__all__ = [
    "ATLAS_FORMAT_VERSION",
    "MANIFEST_NAME",
    "STORES",
    "AtlasConfig",
    "AtlasEntryError",
    "AtlasHouse",
    "AtlasViews",
    "HouseAtlas",
    "HouseBuildResult",
    "Snap",
    "build_atlas",
    "build_house_atlas",
    "clip_provenance",
    "entry_provenance",
    "house_provenance",
    "lattice_points",
    "parse_seeds",
    "snap_statistics",
]

logger = logging.getLogger(__name__)

ATLAS_FORMAT_VERSION = 1
MANIFEST_NAME = "manifest.json"
#: What an entry can store (see the module docstring).
STORES = ("embedding", "grid", "depth", "rgb_points", "rgbd", "regions", "view_depth")
_DEFAULT_STORES = ("embedding", "grid", "depth", "rgb_points", "rgbd")
#: The arrays of each store.
_STORE_ARRAYS = {
    "embedding": ("embedding",),
    "grid": ("grid",),
    "depth": ("depth",),
    "rgb_points": ("rgb_points", "rgb_points_depth"),
    "rgbd": ("rgbd_rgb", "rgbd_depth"),
    "regions": ("regions",),
    "view_depth": ("view_depth",),
}
_DTYPES = ("float16", "float32")
_ON_STALE = ("rebuild", "refuse")
_VIEWS_PER_CALL = 48  # views rendered and encoded per call (bounds the memory of a build)
_SNAP_CANDIDATES = 8  # nearest lattice points checked for line of sight by snap()
_LOCK_NAME = ".atlas.lock"


# ----------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class AtlasConfig:
    """Settings of an atlas (all of them are recorded in, and checked against, every entry)."""

    clip: str = "synthetic_v2"  # CLIP weights for load_clip: "synthetic_v2", a checkpoint path, ...
    clip_seed: int = 0  # seed of random CLIP weights (clip "random" only)
    spacing: float = 0.5  # metres between lattice points on the navigable floor
    n_headings: int = 24  # view directions per lattice point (24 = the agent's 15 deg turns)
    resolution: int = 224  # side of the rendered views in pixels (a multiple of the CLIP grid)
    stores: tuple[str, ...] = _DEFAULT_STORES  # what to store, a subset of atlas.STORES
    dtype: str = "float16"  # on-disk dtype of the features: "float16" or "float32"
    rgb_points_per_side: int = 28  # RGB-D branch points per view side (stride resolution // it)
    rgbd_resolution: int = 16  # side of the L_rgbd targets (a divisor of resolution)

    def __post_init__(self) -> None:
        checks.text(
            "clip",
            self.clip,
            strip=True,
            what="a non-empty CLIP weights spec",
            wrong_type=ValueError,
        )
        clip_seed = checks.integer("clip_seed", self.clip_seed, wrong_type=ValueError)
        object.__setattr__(self, "clip_seed", clip_seed)
        checks.number(
            "spacing",
            self.spacing,
            minimum=0.05,
            maximum=10.0,
            what="metres between lattice points in [0.05, 10]",
            wrong_type=ValueError,
        )
        multiple_of_24 = (
            "a positive multiple of 24 (so the agent's 15-degree headings and the panorama's "
            "30-degree views are directions)"
        )
        n = checks.integer(
            "n_headings", self.n_headings, minimum=24, what=multiple_of_24, wrong_type=ValueError
        )
        if n % 24:
            raise ValueError(f"n_headings: expected {multiple_of_24}, got {n!r}")
        object.__setattr__(self, "n_headings", n)
        for name in ("resolution", "rgb_points_per_side"):
            v = checks.integer(name, getattr(self, name), minimum=1, wrong_type=ValueError)
            object.__setattr__(self, name, v)
        if not isinstance(self.stores, (tuple, list)) or not self.stores:
            raise ValueError(
                f"stores: expected a non-empty subset of {STORES}, got {self.stores!r}"
            )
        unknown = [x for x in self.stores if x not in STORES]
        if unknown:
            raise ValueError(f"stores: expected names from {STORES}, got unknown {unknown}")
        if len(set(self.stores)) != len(self.stores):
            raise ValueError(f"stores: expected no repeated names, got {list(self.stores)}")
        # a canonical order, so the same set of stores is the same config
        object.__setattr__(self, "stores", tuple(x for x in STORES if x in self.stores))
        checks.one_of("dtype", self.dtype, _DTYPES)
        divisor = f"a positive divisor of resolution = {self.resolution}"
        r = checks.integer(
            "rgbd_resolution", self.rgbd_resolution, minimum=1, what=divisor, wrong_type=ValueError
        )
        if self.resolution % r:
            raise ValueError(f"rgbd_resolution: expected {divisor}, got {r!r}")
        object.__setattr__(self, "rgbd_resolution", r)

    @property
    def rgb_stride(self) -> int:
        """Pixel stride of the RGB-D branch points (as ``vln_policy.agent.lift_observation``)."""
        return max(1, self.resolution // self.rgb_points_per_side)

    @property
    def heading_step(self) -> float:
        """Radians between neighbouring view directions."""
        return 2.0 * math.pi / self.n_headings

    def settings(self) -> dict[str, Any]:
        """What an entry's content depends on besides the house and the CLIP weights."""
        out = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("clip", "clip_seed")}
        out["stores"] = list(self.stores)
        out.update(
            format_version=ATLAS_FORMAT_VERSION,
            hfov_deg=geometry.HFOV_DEG,
            camera_height=geometry.CAMERA_HEIGHT,
            depth_max=geometry.DEPTH_MAX,
            depth_mode="median",
            lattice_offset=0.5,
        )
        return out


@dataclass(frozen=True)
class AtlasHouse:
    """The house of an atlas entry: a generated house (``seed``, ``n_rooms``) or a file
    (``path``: a house spec ``.json``, or any trimesh-readable mesh, with a spec ``.json``
    beside it picked up as :meth:`World.from_file` does)."""

    seed: int | None = None  # generated house seed (World.from_seed)
    n_rooms: int = 4  # rooms of a generated house, 2 to 8
    path: str | None = None  # a house spec .json or a mesh file (instead of seed)
    up: str = "auto"  # a mesh file's up axis (World.from_file's ``up``: auto, z, y, -y, ...)

    def __post_init__(self) -> None:
        checks.text(
            "up",
            self.up,
            strip=True,
            what="an axis name such as 'auto', 'z' or 'y'",
            wrong_type=ValueError,
        )
        if self.up != "auto" and (self.path is None or str(self.path).endswith(".json")):
            raise ValueError(
                f"up: only a mesh file's up axis can be given, got up={self.up!r} for {self})"
            )
        if (self.seed is None) == (self.path is None):
            raise ValueError(
                f"house: expected exactly one of seed or path, got seed={self.seed!r}, "
                f"path={self.path!r}"
            )
        if self.seed is not None:
            seed = checks.integer("seed", self.seed, wrong_type=ValueError)
            object.__setattr__(self, "seed", seed)
            n = checks.integer("n_rooms", self.n_rooms, minimum=2, maximum=8, wrong_type=ValueError)
            object.__setattr__(self, "n_rooms", n)
        else:
            if not isinstance(self.path, (str, os.PathLike)) or not str(self.path):
                raise ValueError(f"path: expected a house file path, got {self.path!r}")
            object.__setattr__(self, "path", str(self.path))

    @property
    def key(self) -> str:
        """The entry's folder name: ``house_s<seed>_r<n_rooms>`` or ``file_<stem>``."""
        if self.seed is not None:
            return f"house_s{self.seed}_r{self.n_rooms}"
        return f"file_{Path(str(self.path)).stem}"

    def source_files(self) -> list[Path]:
        """The files the world is built from (none for a generated house)."""
        if self.path is None:
            return []
        p = Path(self.path)
        files = [p]
        if p.suffix != ".json" and p.with_suffix(".json").is_file():
            files.append(p.with_suffix(".json"))
        return files

    def build_world(self) -> Any:
        """The :class:`~hnr_taichi.world.World` of this house."""
        from hnr_taichi.world import World, load_house_spec

        if self.seed is not None:
            return World.from_seed(self.seed, self.n_rooms)
        p = Path(str(self.path))
        if not p.is_file():
            raise ValueError(f"path: expected an existing house file, got {str(p)!r}")
        if p.suffix == ".json":
            return World.from_spec(load_house_spec(p), name=p.stem)
        return World.from_file(p, up=self.up)

    def describe(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "seed": self.seed,
            "n_rooms": self.n_rooms,
            "path": self.path,
            "up": self.up,
        }


def _as_house(house: Any) -> AtlasHouse:
    if isinstance(house, AtlasHouse):
        return house
    if isinstance(house, (str, os.PathLike)):
        return AtlasHouse(path=str(house))
    raise TypeError(
        f"houses: expected AtlasHouse items (or house file paths), got {type(house).__name__}: "
        f"{house!r}"
    )


def parse_seeds(text: str) -> list[int]:
    """House seeds from ``"2000-2063"`` (inclusive), ``"2000,2005"``, a mix, or ``""`` (none).

    Raises:
        ValueError: naming ``seeds`` and the text, for anything else (a descending range too).
    """
    if not isinstance(text, str):
        raise ValueError(f"seeds: expected a str such as '2000-2063' or '2000,2005', got {text!r}")
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(
                f"seeds: expected non-negative ints or ranges such as '2000-2063', got {part!r} "
                f"in {text!r}"
            ) from None
        if a < 0 or b < a:
            raise ValueError(f"seeds: expected an ascending range of seeds >= 0, got {part!r}")
        out.extend(range(a, b + 1))
    if len(set(out)) != len(out):
        raise ValueError(f"seeds: expected each seed once, got repeats in {text!r}")
    return out


class AtlasEntryError(ValueError):
    """An atlas entry that must not be used.

    Attributes:
        reason: ``"missing"`` (no entry, or a build that did not finish), ``"corrupted"``
            (a checksum, shape or manifest does not match) or ``"stale"`` (recorded for another
            house, CLIP or settings than asked).
        entry: the entry's folder.
    """

    def __init__(self, reason: str, entry: str | os.PathLike, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.entry = Path(entry)

    def __reduce__(self) -> tuple[Any, ...]:  # so it crosses process boundaries intact
        return (type(self), (self.reason, str(self.entry), str(self)))


# ----------------------------------------------------------------------------- provenance


def _mesh_sha256(mesh: Any) -> str:
    """SHA-256 of what the renderer and the occupancy grid see of a mesh."""
    h = hashlib.sha256()
    for name in ("vertices", "faces", "face_colors", "face_uv", "face_texture", "face_object"):
        a = getattr(mesh, name)
        h.update(name.encode())
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
    for tex in mesh.textures:
        t = np.ascontiguousarray(tex)
        h.update(str((t.dtype.str, t.shape)).encode())
        h.update(t.tobytes())
    return h.hexdigest()


def house_provenance(house: AtlasHouse, world: Any) -> dict[str, Any]:
    """The identity and content digest of a house as an entry records it.

    ``sha256`` digests the mesh the world renders, the house spec it was built from (if any)
    and the bytes of its source files (for a file house), so a changed catalog, generator,
    spec or mesh file makes every entry of that house stale.
    """
    house = _as_house(house)
    mesh_sha = _mesh_sha256(world.mesh)
    spec_sha = (
        hashlib.sha256(world.spec.to_json().encode()).hexdigest()
        if world.spec is not None
        else None
    )
    files = {p.name: file_sha256(p) for p in house.source_files()}
    content = json.dumps({"mesh": mesh_sha, "spec": spec_sha, "files": files}, sort_keys=True)
    return {
        **house.describe(),
        "sha256": hashlib.sha256(content.encode()).hexdigest(),
        "mesh_sha256": mesh_sha,
        "spec_sha256": spec_sha,
        "files": files,
    }


def clip_provenance(spec: str, encoder: Any | None = None, seed: int = 0) -> dict[str, Any]:
    """``{"spec", "sha256", "kind"}`` of CLIP weights.

    ``kind`` is ``"file"`` (the SHA-256 of the checkpoint file, as HNR pre-training records it,
    ``hnr_taichi.pretrain.clip_file_sha256``) or ``"weights"`` (for random weights and open_clip
    tags: a SHA-256 of the state dict of ``encoder``, loaded from ``spec`` when not given).
    """
    from hnr_taichi.pretrain import clip_file_sha256

    digest = clip_file_sha256(spec)
    if digest is not None:
        return {"spec": spec, "sha256": digest, "kind": "file"}
    if encoder is None:
        encoder = _load_encoder(spec, seed)
    h = hashlib.sha256()
    for name, value in sorted(encoder.model.state_dict().items()):
        h.update(name.encode())
        t = value.detach().cpu().contiguous()
        h.update(str((str(t.dtype), tuple(t.shape))).encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return {"spec": spec, "sha256": h.hexdigest(), "kind": "weights"}


def entry_provenance(
    house: AtlasHouse, cfg: AtlasConfig, world: Any, clip: dict[str, Any]
) -> dict[str, Any]:
    """What an entry of ``house`` built with ``cfg`` and CLIP ``clip`` (a
    :func:`clip_provenance`) records; JSON-normalised (tuples become lists)."""
    occ = world.occupancy
    settings = cfg.settings()
    settings["navigation"] = {
        "cell_size": occ.cell_size,
        "agent_radius": occ.agent_radius,
        "agent_height": occ.agent_height,
    }
    prov = {"house": house_provenance(house, world), "clip": dict(clip), "settings": settings}
    return json.loads(json.dumps(prov))


def _stale_reasons(recorded: dict[str, Any], expected: dict[str, Any]) -> list[str]:
    """Human-readable differences between an entry's provenance and the asked one."""
    out = []
    rh, eh = recorded.get("house") or {}, expected["house"]
    for k in ("key", "seed", "n_rooms"):
        if rh.get(k) != eh.get(k):
            out.append(f"the entry records house {k} {rh.get(k)!r}, asked for {eh.get(k)!r}")
    if rh.get("sha256") != eh["sha256"]:
        out.append(
            f"the entry records house {rh.get('key')!r} with content sha256 {rh.get('sha256')}, "
            f"asked for house {eh['key']!r} with sha256 {eh['sha256']} (the house changed)"
        )
    rc, ec = recorded.get("clip") or {}, expected["clip"]
    if rc.get("sha256") != ec["sha256"]:
        out.append(
            f"the entry records CLIP sha256 {rc.get('sha256')} (spec {rc.get('spec')!r}), asked "
            f"for CLIP sha256 {ec['sha256']} (spec {ec['spec']!r})"
        )
    rs, es = recorded.get("settings") or {}, expected["settings"]
    diff = sorted(k for k in set(rs) | set(es) if rs.get(k) != es.get(k))
    if diff:
        pairs = ", ".join(f"{k}: recorded {rs.get(k)!r}, asked {es.get(k)!r}" for k in diff)
        out.append(f"the entry records other atlas settings ({pairs})")
    return out


def _manifest_digest(manifest: dict[str, Any]) -> str:
    """SHA-256 of a manifest's canonical JSON without its own ``sha256`` field."""
    rest = {k: v for k, v in manifest.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()


def _read_manifest(entry: Path) -> dict[str, Any]:
    """The manifest of an entry, or AtlasEntryError (missing / corrupted)."""
    path = entry / MANIFEST_NAME
    if not path.is_file():
        what = "has no manifest (a build that did not finish)" if entry.is_dir() else "is missing"
        raise AtlasEntryError("missing", entry, f"atlas entry {str(entry)!r} {what}")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(manifest, dict) or not isinstance(manifest.get("arrays"), dict):
            raise ValueError("not an atlas manifest object")
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise AtlasEntryError(
            "corrupted", entry, f"atlas entry {str(entry)!r}: {MANIFEST_NAME} is unreadable ({exc})"
        ) from None
    if manifest.get("sha256") != _manifest_digest(manifest):
        raise AtlasEntryError(
            "corrupted",
            entry,
            f"atlas entry {str(entry)!r}: {MANIFEST_NAME} does not match its own SHA-256 "
            f"(corrupted)",
        )
    if manifest.get("format") != "hnr-atlas" or manifest.get("version") != ATLAS_FORMAT_VERSION:
        raise AtlasEntryError(
            "stale",
            entry,
            f"atlas entry {str(entry)!r}: the entry records format "
            f"{manifest.get('format')!r} version {manifest.get('version')!r}, asked for "
            f"'hnr-atlas' version {ATLAS_FORMAT_VERSION}",
        )
    return manifest


def _check_entry(
    entry: Path, expected: dict[str, Any] | None, verify: bool = True
) -> dict[str, Any]:
    """The manifest of a usable entry; AtlasEntryError when it is missing, corrupted (a file's
    SHA-256 or shape differs from the manifest) or stale (provenance differs from ``expected``).
    Provenance is compared before the (slower) checksums."""
    manifest = _read_manifest(entry)
    if expected is not None:
        reasons = _stale_reasons(manifest.get("provenance") or {}, expected)
        if reasons:
            raise AtlasEntryError(
                "stale", entry, f"atlas entry {str(entry)!r} is stale: " + "; ".join(reasons)
            )
    arrays = manifest["arrays"]
    if not {"points", "lattice"} <= set(arrays) or not all(
        isinstance(i, dict) and isinstance(i.get("file"), str) and Path(i["file"]).name == i["file"]
        for i in arrays.values()
    ):
        raise AtlasEntryError(
            "corrupted", entry, f"atlas entry {str(entry)!r}: {MANIFEST_NAME} lists bad arrays"
        )
    for info in arrays.values():
        p = entry / info["file"]
        if not p.is_file():
            raise AtlasEntryError(
                "corrupted", entry, f"atlas entry {str(entry)!r}: array file {p.name!r} is missing"
            )
        if verify and file_sha256(p) != info.get("sha256"):
            raise AtlasEntryError(
                "corrupted",
                entry,
                f"atlas entry {str(entry)!r}: {p.name} does not match its SHA-256 in "
                f"{MANIFEST_NAME} (truncated or corrupted)",
            )
        if not verify and p.stat().st_size != info.get("bytes"):
            raise AtlasEntryError(
                "corrupted",
                entry,
                f"atlas entry {str(entry)!r}: {p.name} has {p.stat().st_size} bytes, the manifest "
                f"records {info.get('bytes')} (truncated or corrupted)",
            )
    return manifest


# ----------------------------------------------------------------------------- lattice


def lattice_points(world: Any, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The navigable lattice of a world: one floor point per lattice square with floor.

    Lattice square ``(i, j)`` covers x in ``[i s, (i + 1) s)`` and y in ``[j s, (j + 1) s)``
    (``s = spacing``). Its point is the square's centre ``((i + 1/2) s, (j + 1/2) s)`` when that
    is navigable, else the centre of the square's navigable occupancy cell nearest to it (so
    narrow corridors, doorways and the floor beside furniture get points too); squares without
    navigable floor get none.

    Returns:
        ``(lattice [n_points, 2] int64, points [n_points, 3] float64)``: the squares ``(i, j)``
        in row-major order and their floor points (z = the floor height).
    """
    s = float(spacing)
    occ = world.occupancy
    cells = np.argwhere(occ.navigable)
    if len(cells) == 0:
        return np.zeros((0, 2), np.int64), np.zeros((0, 3))
    xy = occ.cell_centre(cells)
    square = np.floor(xy / s).astype(np.int64)
    centre = (square + 0.5) * s
    dist = np.linalg.norm(xy - centre, axis=1)
    order = np.lexsort((dist, square[:, 1], square[:, 0]))
    sq = square[order]
    first = np.ones(len(sq), bool)
    first[1:] = (sq[1:] != sq[:-1]).any(1)
    ij = sq[first]
    pts = xy[order][first].copy()
    at_centre = occ.is_navigable((ij + 0.5) * s)
    pts[at_centre] = (ij[at_centre] + 0.5) * s
    points = np.concatenate([pts, np.full((len(pts), 1), occ.floor_z)], 1)
    return ij, points


# ----------------------------------------------------------------------------- reader


class Snap(NamedTuple):
    """Where :meth:`HouseAtlas.snap` puts a pose (arrays ``[n]`` for ``n`` poses, scalars for
    one).

    Attributes:
        index: lattice point index.
        heading_index: view direction index, the snapped heading is ``heading_index * step``.
        point: ``[3]`` (``[n, 3]``) the lattice floor point.
        heading: the snapped heading in radians, ``[0, 2 pi)``.
        position_error: horizontal distance in metres from the pose to its lattice point.
        heading_error: absolute heading difference in radians (at most half a step).
    """

    index: Any
    heading_index: Any
    point: np.ndarray
    heading: Any
    position_error: Any
    heading_error: Any


class AtlasViews(NamedTuple):
    """Stored views of one lattice point (``None`` for what the atlas does not store).

    Attributes:
        directions: ``[n_views]`` int64 direction indices.
        poses: ``[n_views, 4, 4]`` float64 camera-to-world.
        embedding: ``[n_views, D]`` float32.
        grid: ``[n_views, gh, gw, D]`` float32.
        depth: ``[n_views, gh, gw]`` float32 median region depth (lifting depth).
        rgb_points: ``[n_views, p, p, 3]`` uint8 every ``stride``-th pixel.
        rgb_points_depth: ``[n_views, p, p]`` float32 their z-depth.
        rgbd_rgb: ``[n_views, r, r, 3]`` float32 area-averaged RGB in [0, 1].
        rgbd_depth: ``[n_views, r, r]`` float32 median depth.
        regions: ``[n_views, gh * gw, D]`` float32 crop embeddings of the grid cells.
        view_depth: ``[n_views, resolution, resolution]`` float32 the rendered z-depth (the
            waypoint predictor's input).
    """

    directions: torch.Tensor
    poses: torch.Tensor
    embedding: torch.Tensor | None
    grid: torch.Tensor | None
    depth: torch.Tensor | None
    rgb_points: torch.Tensor | None
    rgb_points_depth: torch.Tensor | None
    rgbd_rgb: torch.Tensor | None
    rgbd_depth: torch.Tensor | None
    regions: torch.Tensor | None
    view_depth: torch.Tensor | None = None


class HouseAtlas:
    """The atlas entry of one house, its arrays memory-mapped (read lazily).

    Open one with :meth:`open`, which refuses (``AtlasEntryError``, a ``ValueError``) an entry
    that is missing, corrupted or stale. Array accessors return float32 (uint8 for RGB) torch
    tensors copied out of the memory maps.
    """

    def __init__(self, entry: Path, manifest: dict[str, Any], world: Any) -> None:
        self.entry = Path(entry)
        self.manifest = manifest
        self.world = world
        s = manifest["provenance"]["settings"]
        self.spacing = float(s["spacing"])
        self.n_headings = int(s["n_headings"])
        self.stores = tuple(s["stores"])
        self._arrays = {
            name: np.load(self.entry / info["file"], mmap_mode="r", allow_pickle=False)
            for name, info in manifest["arrays"].items()
        }
        for name, arr in self._arrays.items():
            info = manifest["arrays"][name]
            if list(arr.shape) != list(info["shape"]) or arr.dtype.str != info["dtype"]:
                raise AtlasEntryError(
                    "corrupted",
                    self.entry,
                    f"atlas entry {str(self.entry)!r}: {info['file']} holds {arr.dtype.str} "
                    f"{list(arr.shape)}, the manifest records {info['dtype']} {info['shape']}",
                )
        self.points = np.array(self._arrays["points"], np.float64)  # [n_points, 3]
        self.lattice = np.array(self._arrays["lattice"], np.int64)  # [n_points, 2]
        from scipy.spatial import cKDTree

        self._tree = cKDTree(self.points[:, :2])

    @classmethod
    def open(
        cls,
        out_dir: str | os.PathLike,
        house: AtlasHouse | str | os.PathLike,
        cfg: AtlasConfig,
        *,
        world: Any | None = None,
        clip: dict[str, Any] | None = None,
        verify: bool = True,
    ) -> HouseAtlas:
        """Open the entry of ``house`` in ``out_dir`` built with ``cfg``.

        Args:
            out_dir: the atlas folder.
            house: the house asked for; its world is built (for its content digest and for
                line-of-sight snapping) unless ``world`` is given.
            cfg: the settings and CLIP asked for.
            world: the house's :class:`~hnr_taichi.world.World`, when already built.
            clip: a :func:`clip_provenance` of ``cfg.clip`` (computed when not given; pass it
                when opening many houses).
            verify: check every array file's SHA-256 (False: only their sizes).

        Raises:
            AtlasEntryError: missing, corrupted or stale entry (the message names what the entry
                records and what was asked).
        """
        if not isinstance(cfg, AtlasConfig):
            raise TypeError(f"cfg: expected an AtlasConfig, got {type(cfg).__name__}")
        house = _as_house(house)
        world = house.build_world() if world is None else world
        clip = clip_provenance(cfg.clip, seed=cfg.clip_seed) if clip is None else clip
        expected = entry_provenance(house, cfg, world, clip)
        entry = Path(out_dir) / house.key
        manifest = _check_entry(entry, expected, verify=verify)
        return cls(entry, manifest, world)

    @classmethod
    def open_recorded(
        cls,
        out_dir: str | os.PathLike,
        house: AtlasHouse | str | os.PathLike,
        clip: str,
        *,
        clip_seed: int = 0,
        world: Any | None = None,
        clip_info: dict[str, Any] | None = None,
        verify: bool = True,
    ) -> HouseAtlas:
        """Open the entry of ``house`` with the settings its manifest records (a reader that
        does not choose the lattice, e.g. policy training), checked against ``clip`` and the
        house as :meth:`open` checks them.

        Raises:
            AtlasEntryError: missing, corrupted or stale entry, or settings this version of
                the atlas cannot read.
        """
        house = _as_house(house)
        entry = Path(out_dir) / house.key
        recorded = (_read_manifest(entry).get("provenance") or {}).get("settings") or {}
        names = {f.name for f in dataclasses.fields(AtlasConfig)} - {"clip", "clip_seed"}
        kw = {k: (tuple(v) if k == "stores" else v) for k, v in recorded.items() if k in names}
        try:
            cfg = AtlasConfig(clip=clip, clip_seed=clip_seed, **kw)
        except (TypeError, ValueError) as exc:
            raise AtlasEntryError(
                "stale", entry, f"atlas entry {str(entry)!r} records unreadable settings: {exc}"
            ) from None
        return cls.open(out_dir, house, cfg, world=world, clip=clip_info, verify=verify)

    # ------------------------------------------------------------------ properties
    @property
    def key(self) -> str:
        return self.entry.name

    @property
    def provenance(self) -> dict[str, Any]:
        return self.manifest["provenance"]

    @property
    def n_points(self) -> int:
        return int(len(self.points))

    @property
    def headings(self) -> np.ndarray:
        """``[n_headings]`` yaw in radians of each view direction."""
        return np.arange(self.n_headings) * (2.0 * math.pi / self.n_headings)

    @property
    def nbytes(self) -> int:
        """Bytes on disk of the entry (arrays and manifest)."""
        return sum(p.stat().st_size for p in self.entry.iterdir() if p.is_file())

    def __repr__(self) -> str:
        return (
            f"HouseAtlas({self.key!r}, n_points={self.n_points}, n_headings={self.n_headings}, "
            f"spacing={self.spacing}, stores={self.stores})"
        )

    # ------------------------------------------------------------------ snapping
    def snap(self, position: Any, heading: Any) -> Snap:
        """Snap agent poses to the lattice.

        Args:
            position: ``[3]`` (or ``[2]``) floor point, or ``[n, 3|2]``.
            heading: yaw in radians (CCW from +x), a scalar or ``[n]``.

        Returns:
            :class:`Snap`. The lattice point is the nearest one reachable by a straight
            navigable segment from the position (checked among the ``8`` nearest; the nearest
            overall when none is), the heading index the nearest direction.
        """
        p = np.asarray(position, np.float64)
        single = p.ndim == 1
        p = np.atleast_2d(p)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise ValueError(f"position: expected shape [3], [2] or [n, 3|2], got {list(p.shape)}")
        h = np.asarray(heading, np.float64).reshape(-1)
        if len(h) == 1 and len(p) > 1:
            h = np.full(len(p), h[0])
        if len(h) != len(p):
            raise ValueError(
                f"heading: expected {len(p)} headings (one per position), got {len(h)}"
            )
        if not (np.isfinite(p).all() and np.isfinite(h).all()):
            raise ValueError("position, heading: expected finite values, got NaN or inf")
        xy = p[:, :2]
        k = min(_SNAP_CANDIDATES, self.n_points)
        dist, idx = self._tree.query(xy, k=k)
        dist, idx = dist.reshape(len(xy), k), idx.reshape(len(xy), k)
        choice = idx[:, 0].copy()
        occ = self.world.occupancy if self.world is not None else None
        if occ is not None:
            for r in range(len(xy)):
                for c in range(k):
                    if occ.segment_navigable(xy[r], self.points[idx[r, c], :2]):
                        choice[r] = idx[r, c]
                        break
        err = np.linalg.norm(self.points[choice, :2] - xy, axis=1)
        step = 2.0 * math.pi / self.n_headings
        hi = np.rint(np.mod(h, 2.0 * math.pi) / step).astype(np.int64) % self.n_headings
        herr = np.abs(geometry.wrap_angle(h - hi * step))
        out = Snap(choice, hi, self.points[choice], hi * step, err, herr)
        if single:
            return Snap(
                int(choice[0]),
                int(hi[0]),
                self.points[choice[0]].copy(),
                float(hi[0] * step),
                float(err[0]),
                float(herr[0]),
            )
        return out

    # ------------------------------------------------------------------ views
    def panorama_directions(self, heading_index: int) -> np.ndarray:
        """``[12]`` direction indices of the panorama at ``heading_index``: view ``k`` looks at
        ``heading + k * 30 deg``."""
        hi = self._check_index(heading_index, self.n_headings, "heading_index")
        per_view = self.n_headings // geometry.N_VIEWS
        return (hi + per_view * np.arange(geometry.N_VIEWS)) % self.n_headings

    def _check_index(self, value: Any, n: int, name: str) -> int:
        return checks.integer(name, value, minimum=0, maximum=n - 1, what=f"an index in [0, {n})")

    def _get(self, name: str, index: int, directions: np.ndarray) -> torch.Tensor | None:
        arr = self._arrays.get(name)
        if arr is None:
            return None
        block = np.asarray(arr[index][directions])
        if block.dtype == np.uint8:
            return torch.from_numpy(block.copy())
        return torch.from_numpy(block.astype(np.float32))

    def views(self, index: int, directions: Any) -> AtlasViews:
        """Everything stored of the views of lattice point ``index`` looking at ``directions``
        (``[n_views]`` direction indices)."""
        i = self._check_index(index, self.n_points, "index")
        d = np.asarray(directions, np.int64).reshape(-1)
        if ((d < 0) | (d >= self.n_headings)).any():
            raise ValueError(
                f"directions: expected indices in [0, {self.n_headings}), got {d.tolist()}"
            )
        cam = np.repeat(self.points[i][None], len(d), 0)
        cam[:, 2] += geometry.CAMERA_HEIGHT
        poses = geometry.camera_to_world(cam, d * (2.0 * math.pi / self.n_headings))
        return AtlasViews(
            torch.from_numpy(d),
            poses,
            *(
                self._get(name, i, d)
                for name in (
                    "embedding",
                    "grid",
                    "depth",
                    "rgb_points",
                    "rgb_points_depth",
                    "rgbd_rgb",
                    "rgbd_depth",
                    "regions",
                    "view_depth",
                )
            ),
        )

    def panorama(self, index: int, heading_index: int) -> AtlasViews:
        """The 12-view panorama at lattice point ``index`` and heading ``heading_index``; its
        poses are exactly ``geometry.panorama_poses`` of the point and heading."""
        views = self.views(index, self.panorama_directions(heading_index))
        return views._replace(poses=self.panorama_poses(index, heading_index))

    def panorama_poses(self, index: int, heading_index: int) -> torch.Tensor:
        """``[12, 4, 4]`` float64 camera-to-world of a panorama (as ``lift_observation``)."""
        i = self._check_index(index, self.n_points, "index")
        hi = self._check_index(heading_index, self.n_headings, "heading_index")
        heading = hi * (2.0 * math.pi / self.n_headings)
        return geometry.panorama_poses(
            torch.as_tensor(self.points[i], dtype=torch.float64)[None],
            torch.tensor([heading], dtype=torch.float64),
        )[0]

    def feature_cloud(self, index: int, heading_index: int, step: int = 0) -> FeatureCloud:
        """The panorama's grid features lifted with its stored depth (``lift_features``): the
        same cloud as lifting a live render-and-encode at this pose."""
        pano = self.panorama(index, heading_index)
        if pano.grid is None or pano.depth is None:
            raise ValueError(
                f"feature_cloud: needs the stores 'grid' and 'depth', this atlas has {self.stores}"
            )
        return lift_features(pano.grid, pano.depth, pano.poses, step=step)

    def rgb_cloud(self, index: int, heading_index: int) -> RGBPointCloud:
        """The panorama's RGB-D branch points (``RGBPointCloud.from_views`` of every
        ``stride``-th pixel), as ``lift_observation`` and pre-training lift them."""
        pano = self.panorama(index, heading_index)
        if pano.rgb_points is None:
            raise ValueError(
                f"rgb_cloud: needs the store 'rgb_points', this atlas has {self.stores}"
            )
        return RGBPointCloud.from_views(
            pano.rgb_points.numpy(), pano.rgb_points_depth.numpy(), pano.poses, stride=1
        )


def snap_statistics(atlas: HouseAtlas, n_samples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Errors of snapping uniformly random navigable poses (random headings) to the atlas.

    Returns:
        ``{"n_samples", "position_error_m": {"mean", "p95", "max"}, "within_half_diagonal"
        (fraction within spacing * sqrt(2) / 2), "heading_error_deg": {"mean", "max"}}``.
    """
    n_samples = checks.integer("n_samples", n_samples, minimum=1, wrong_type=ValueError)
    rng = np.random.default_rng([int(seed), 4099])
    pos = atlas.world.sample_navigable_point(rng, n_samples)
    heading = rng.uniform(-math.pi, math.pi, n_samples)
    snap = atlas.snap(pos, heading)
    e = np.asarray(snap.position_error)
    he = np.degrees(np.asarray(snap.heading_error))
    return {
        "n_samples": int(n_samples),
        "position_error_m": {
            "mean": float(e.mean()),
            "p95": float(np.percentile(e, 95)),
            "max": float(e.max()),
        },
        "within_half_diagonal": float(np.mean(e <= atlas.spacing * math.sqrt(0.5) + 1e-9)),
        "heading_error_deg": {"mean": float(he.mean()), "max": float(he.max())},
    }


# ----------------------------------------------------------------------------- builder


@dataclass(frozen=True)
class HouseBuildResult:
    """What building (or checking) one house's entry did.

    Attributes:
        key: the entry's folder name.
        status: ``"skipped"`` (a complete, valid entry was there), ``"built"`` (none was) or
            ``"rebuilt"`` (one was there but missing, corrupted or stale: ``problem`` says).
        problem: why an existing entry was rebuilt, else None.
        seconds: time spent on this house in this run.
        build_seconds: time the entry took to build (recorded in its manifest).
        bytes: the entry's size on disk.
        n_points: lattice points.
        n_views: stored views (``n_points * n_headings``).
        entry: the entry's folder.
        snap: :func:`snap_statistics` when asked for, else None.
    """

    key: str
    status: str
    problem: str | None
    seconds: float
    build_seconds: float
    bytes: int
    n_points: int
    n_views: int
    entry: str
    snap: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _load_encoder(spec: str, seed: int = 0) -> Any:
    from hnr_taichi.clip import ClipEncoder, load_clip

    return ClipEncoder(load_clip(spec, seed=seed), batch_size=_VIEWS_PER_CALL)


@contextlib.contextmanager
def _reproducible(world: Any, encoder: Any) -> Iterator[None]:
    """One torch thread, one raycasting thread and CLIP batches of ``_VIEWS_PER_CALL`` views
    (restored afterwards), so an entry's bytes do not depend on who builds it."""
    threads = torch.get_num_threads()
    ray_threads = world.renderer.n_threads
    batch_size = encoder.batch_size
    torch.set_num_threads(1)
    world.renderer.n_threads = 1
    encoder.batch_size = _VIEWS_PER_CALL
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        world.renderer.n_threads = ray_threads
        encoder.batch_size = batch_size


class _ArrayWriter:
    """Streams an ``.npy`` file row block by row block through ``atomic_open``, hashing it."""

    def __init__(self, stack: contextlib.ExitStack, path: Path, shape: tuple, dtype: Any):
        self.path = path
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self.handle = stack.enter_context(atomic_open(path, "wb"))
        self.hash = hashlib.sha256()
        self.rows = 0
        self.bytes = 0
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(
            header,
            {
                "descr": np.lib.format.dtype_to_descr(self.dtype),
                "fortran_order": False,
                "shape": self.shape,
            },
        )
        self._write(header.getvalue())

    def _write(self, data: bytes) -> None:
        self.handle.write(data)
        self.hash.update(data)
        self.bytes += len(data)

    def write(self, block: np.ndarray) -> None:
        block = np.ascontiguousarray(block, dtype=self.dtype)
        if block.shape[1:] != self.shape[1:]:
            raise RuntimeError(
                f"{self.path.name}: block of shape {block.shape}, expected [*, {self.shape[1:]}]"
            )
        self.rows += block.shape[0]
        self._write(block.tobytes())

    def info(self) -> dict[str, Any]:
        if self.rows != self.shape[0]:
            raise RuntimeError(f"{self.path.name}: wrote {self.rows} rows of {self.shape[0]}")
        return {
            "file": self.path.name,
            "shape": list(self.shape),
            "dtype": self.dtype.str,
            "sha256": self.hash.hexdigest(),
            "bytes": self.bytes,
        }


def _encode_views(
    world: Any,
    encoder: Any,
    cfg: AtlasConfig,
    points: np.ndarray,
) -> dict[str, np.ndarray]:
    """Render and encode every direction of lattice ``points`` ``[c, 3]``; arrays ``[c, H,
    ...]`` keyed by array name."""
    c, n_dir = len(points), cfg.n_headings
    res = cfg.resolution
    yaws = np.tile(np.arange(n_dir) * cfg.heading_step, c)
    r = world.render_views(np.repeat(points, n_dir, 0), yaws, resolution=res, ids=False)
    rgb = torch.from_numpy(r.rgb)
    depth = torch.from_numpy(r.depth)
    gh, gw = encoder.grid_size
    out: dict[str, np.ndarray] = {}
    stores = cfg.stores
    if "embedding" in stores or "grid" in stores:
        feats = encoder.encode_views(rgb)
        if "embedding" in stores:
            out["embedding"] = feats.embedding.cpu().numpy()
        if "grid" in stores:
            out["grid"] = feats.grid.cpu().numpy()
    if "depth" in stores:
        out["depth"] = geometry.downsize_depth(depth, gh, gw).numpy()
    if "rgb_points" in stores:
        s = cfg.rgb_stride
        out["rgb_points"] = r.rgb[:, ::s, ::s]
        out["rgb_points_depth"] = r.depth[:, ::s, ::s]
    if "rgbd" in stores:
        q = cfg.rgbd_resolution
        x = rgb.permute(0, 3, 1, 2).float() / 255.0
        out["rgbd_rgb"] = F.interpolate(x, size=(q, q), mode="area").permute(0, 2, 3, 1).numpy()
        out["rgbd_depth"] = geometry.downsize_depth(depth, q, q).float().numpy()
    if "regions" in stores:
        from hnr_taichi.clip import grid_cell_boxes

        n_cells = gh * gw
        boxes = grid_cell_boxes(res, res, gh, gw).repeat(len(rgb), 1)
        view_index = torch.arange(len(rgb)).repeat_interleave(n_cells)
        crops = encoder.crop_embeddings(rgb, boxes, view_index)
        out["regions"] = crops.reshape(len(rgb), n_cells, -1).cpu().numpy()
    if "view_depth" in stores:
        out["view_depth"] = r.depth.astype(np.float16)
    return {k: v.reshape(c, n_dir, *v.shape[1:]) for k, v in out.items()}


def _array_specs(cfg: AtlasConfig, n: int, encoder: Any) -> dict[str, tuple[tuple, Any]]:
    gh, gw = encoder.grid_size
    d = encoder.embed_dim
    h = cfg.n_headings
    f = np.dtype(cfg.dtype)
    p = len(range(0, cfg.resolution, cfg.rgb_stride))
    q = cfg.rgbd_resolution
    specs = {
        "embedding": ((n, h, d), f),
        "grid": ((n, h, gh, gw, d), f),
        "depth": ((n, h, gh, gw), np.float32),
        "rgb_points": ((n, h, p, p, 3), np.uint8),
        "rgb_points_depth": ((n, h, p, p), np.float32),
        "rgbd_rgb": ((n, h, q, q, 3), f),
        "rgbd_depth": ((n, h, q, q), np.float32),
        "regions": ((n, h, gh * gw, d), f),
        "view_depth": ((n, h, cfg.resolution, cfg.resolution), np.float16),
    }
    names = [a for s in cfg.stores for a in _STORE_ARRAYS[s]]
    return {a: specs[a] for a in names}


def _entry_files() -> list[str]:
    names = ["points", "lattice", *[a for arrays in _STORE_ARRAYS.values() for a in arrays]]
    return [f"{a}.npy" for a in names] + [MANIFEST_NAME]


def _entry_bytes(entry: Path, manifest: dict[str, Any]) -> int:
    files = [entry / i["file"] for i in manifest["arrays"].values()] + [entry / MANIFEST_NAME]
    return sum(p.stat().st_size for p in files if p.is_file())


def _check_encoder(encoder: Any, cfg: AtlasConfig) -> None:
    if not getattr(encoder, "supports_grid", False):
        raise ValueError(
            f"clip: expected CLIP weights with a ViT grid (patch tokens), got {cfg.clip!r}"
        )
    gh, gw = encoder.grid_size
    if cfg.resolution % gh or cfg.resolution % gw:
        raise ValueError(
            f"resolution: expected a multiple of the CLIP grid {gh} x {gw} (so each grid cell "
            f"has a whole block of depth pixels), got {cfg.resolution}"
        )


def build_house_atlas(
    house: AtlasHouse | str | os.PathLike,
    cfg: AtlasConfig,
    out_dir: str | os.PathLike,
    *,
    encoder: Any | None = None,
    world: Any | None = None,
    clip: dict[str, Any] | None = None,
    on_stale: str = "rebuild",
    snap_samples: int = 0,
    snap_seed: int = 0,
) -> HouseBuildResult:
    """Build (or keep) the atlas entry of one house in ``out_dir/<house.key>``.

    A complete entry whose checksums and provenance match is kept (``"skipped"``). Otherwise
    the entry is rendered and encoded in blocks of lattice points, every array streamed
    atomically to its ``.npy`` file and the manifest written last; an existing entry that was
    incomplete, corrupted or stale is rebuilt with a warning naming why (or, when stale and
    ``on_stale="refuse"``, an :class:`AtlasEntryError` naming both provenances is raised).

    Args:
        house: the house.
        cfg: atlas settings and CLIP.
        out_dir: the atlas folder.
        encoder: a :class:`~hnr_taichi.clip.ClipEncoder` of ``cfg.clip`` (loaded when None).
        world: the house's world (built when None).
        clip: :func:`clip_provenance` of the encoder (computed when None).
        on_stale: ``"rebuild"`` or ``"refuse"`` an entry of another house, CLIP or settings.
        snap_samples: random poses for :func:`snap_statistics` (0: none).
        snap_seed: their seed.
    """
    t0 = time.perf_counter()
    house = _as_house(house)
    if not isinstance(cfg, AtlasConfig):
        raise TypeError(f"cfg: expected an AtlasConfig, got {type(cfg).__name__}")
    checks.one_of("on_stale", on_stale, _ON_STALE)
    snap_samples = checks.integer("snap_samples", snap_samples, minimum=0, wrong_type=ValueError)
    world = house.build_world() if world is None else world
    encoder = _load_encoder(cfg.clip, cfg.clip_seed) if encoder is None else encoder
    _check_encoder(encoder, cfg)
    clip = clip_provenance(cfg.clip, encoder) if clip is None else clip
    expected = entry_provenance(house, cfg, world, clip)
    entry = Path(out_dir) / house.key
    problem: str | None = None
    try:
        manifest = _check_entry(entry, expected, verify=True)
    except AtlasEntryError as exc:
        if exc.reason == "stale" and on_stale == "refuse":
            raise
        existed = entry.is_dir() and any(entry.iterdir())
        problem = str(exc) if existed else None
        if problem is not None:
            logger.warning("%s; rebuilding it", problem)
        manifest = _write_entry(house, cfg, entry, world, encoder, expected, t0)
        status = "rebuilt" if problem is not None else "built"
    else:
        status = "skipped"
        logger.info("atlas entry %s is complete and valid; kept", entry)
    snap = None
    if snap_samples:
        atlas = HouseAtlas(entry, manifest, world)
        snap = snap_statistics(atlas, snap_samples, snap_seed)
    n = int(manifest["n_points"])
    return HouseBuildResult(
        key=house.key,
        status=status,
        problem=problem,
        seconds=time.perf_counter() - t0,
        build_seconds=float(manifest["build_seconds"]),
        bytes=_entry_bytes(entry, manifest),
        n_points=n,
        n_views=n * int(manifest["n_headings"]),
        entry=str(entry),
        snap=snap,
    )


def _write_entry(
    house: AtlasHouse,
    cfg: AtlasConfig,
    entry: Path,
    world: Any,
    encoder: Any,
    provenance: dict[str, Any],
    t0: float,
) -> dict[str, Any]:
    """Render, encode and write one entry (manifest last); returns the manifest."""
    entry.mkdir(parents=True, exist_ok=True)
    for name in _entry_files():
        remove_stale_temporaries(entry / name)  # left by a killed build of this entry
    # the old manifest goes first: a build killed from here on leaves an entry without one
    with contextlib.suppress(FileNotFoundError):
        (entry / MANIFEST_NAME).unlink()
    lattice, points = lattice_points(world, cfg.spacing)
    n = len(points)
    if n == 0:
        raise ValueError(
            f"spacing: house {house.key} has no navigable lattice point at {cfg.spacing} m; "
            f"expected a smaller spacing"
        )
    specs = _array_specs(cfg, n, encoder)
    per_call = max(1, _VIEWS_PER_CALL // cfg.n_headings)
    with _reproducible(world, encoder), contextlib.ExitStack() as stack:
        writers = {
            "points": _ArrayWriter(stack, entry / "points.npy", points.shape, np.float64),
            "lattice": _ArrayWriter(stack, entry / "lattice.npy", lattice.shape, np.int64),
        }
        writers["points"].write(points)
        writers["lattice"].write(lattice)
        for name, (shape, dtype) in specs.items():
            writers[name] = _ArrayWriter(stack, entry / f"{name}.npy", shape, dtype)
        for start in range(0, n, per_call):
            block = _encode_views(world, encoder, cfg, points[start : start + per_call])
            for name in specs:
                writers[name].write(block[name])
        arrays = {name: w.info() for name, w in writers.items()}
    gh, gw = encoder.grid_size
    manifest = {
        "format": "hnr-atlas",
        "version": ATLAS_FORMAT_VERSION,
        "key": house.key,
        "provenance": provenance,
        "n_points": n,
        "n_headings": cfg.n_headings,
        "grid_size": [gh, gw],
        "embed_dim": int(encoder.embed_dim),
        "arrays": arrays,
        "build_seconds": time.perf_counter() - t0,
        "versions": read_versions(),
        "git_revision": git_revision(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    manifest = json.loads(json.dumps(manifest))
    manifest["sha256"] = _manifest_digest(manifest)
    atomic_write_json(entry / MANIFEST_NAME, manifest, indent=1)
    logger.info(
        "atlas entry %s: %d points x %d directions in %.1f s",
        entry,
        n,
        cfg.n_headings,
        manifest["build_seconds"],
    )
    return manifest


# ----------------------------------------------------------------------------- parallel build

_WORKER: dict[str, Any] = {}


def _worker_init(spec: str, seed: int) -> None:
    torch.set_num_threads(1)
    _WORKER["encoder"] = _load_encoder(spec, seed)


def _worker_build(
    house: AtlasHouse,
    cfg: AtlasConfig,
    out_dir: str,
    clip: dict[str, Any],
    on_stale: str,
    snap_samples: int,
    snap_seed: int,
) -> HouseBuildResult:
    return build_house_atlas(
        house,
        cfg,
        out_dir,
        encoder=_WORKER["encoder"],
        clip=clip,
        on_stale=on_stale,
        snap_samples=snap_samples,
        snap_seed=snap_seed,
    )


@contextlib.contextmanager
def _build_lock(out_dir: Path) -> Iterator[None]:
    """One build per atlas folder at a time (an advisory lock the OS drops with the process)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with open(out_dir / _LOCK_NAME, "a+b") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ValueError(
                f"out_dir: another atlas build is running in {str(out_dir)!r}; expected one "
                f"build per folder at a time"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def build_atlas(
    houses: Sequence[AtlasHouse | str | os.PathLike],
    cfg: AtlasConfig,
    out_dir: str | os.PathLike,
    workers: int = 1,
    *,
    on_stale: str = "rebuild",
    snap_samples: int = 0,
    snap_seed: int = 0,
    progress: Callable[[HouseBuildResult], None] | None = None,
) -> list[HouseBuildResult]:
    """Build the atlas of ``houses`` in ``out_dir``, in parallel over houses, incrementally.

    Complete, valid entries are kept; missing, incomplete (a killed build resumes here),
    corrupted or stale ones are (re)built by :func:`build_house_atlas`. With ``workers > 1``
    the houses go to a pool of ``spawn`` processes (one CLIP encoder and one torch thread
    each); ``workers=1`` builds in this process. A house that fails does not stop the others:
    the first failure is raised once every house was attempted.

    Args:
        houses: the houses (distinct keys).
        cfg: atlas settings and CLIP.
        out_dir: the atlas folder (created); one build per folder at a time.
        workers: processes, >= 1 (at most one per house is used).
        on_stale: ``"rebuild"`` or ``"refuse"`` entries recorded for another house, CLIP or
            settings.
        snap_samples, snap_seed: :func:`snap_statistics` per house (0: none).
        progress: called with each house's result as it finishes.

    Returns:
        One :class:`HouseBuildResult` per house, in the order of ``houses``.
    """
    if not isinstance(cfg, AtlasConfig):
        raise TypeError(f"cfg: expected an AtlasConfig, got {type(cfg).__name__}")
    if isinstance(houses, (str, os.PathLike, AtlasHouse)):
        raise TypeError(f"houses: expected a sequence of houses, got one {houses!r}")
    items = [_as_house(h) for h in houses]
    if not items:
        raise ValueError("houses: expected at least one house, got none")
    keys = [h.key for h in items]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"houses: expected distinct houses, got {dup} more than once")
    workers = checks.integer("workers", workers, minimum=1, wrong_type=ValueError)
    checks.one_of("on_stale", on_stale, _ON_STALE)
    snap_samples = checks.integer("snap_samples", snap_samples, minimum=0, wrong_type=ValueError)
    out = Path(out_dir)
    workers = min(workers, len(items))
    results: dict[str, HouseBuildResult] = {}
    failures: list[tuple[str, BaseException]] = []

    def done(key: str, result: HouseBuildResult) -> None:
        results[key] = result
        if progress is not None:
            progress(result)

    with _build_lock(out):
        if workers == 1:
            encoder = _load_encoder(cfg.clip, cfg.clip_seed)
            _check_encoder(encoder, cfg)
            clip = clip_provenance(cfg.clip, encoder)
            for house in items:
                try:
                    done(
                        house.key,
                        build_house_atlas(
                            house,
                            cfg,
                            out,
                            encoder=encoder,
                            clip=clip,
                            on_stale=on_stale,
                            snap_samples=snap_samples,
                            snap_seed=snap_seed,
                        ),
                    )
                except Exception as exc:  # the other houses still get built
                    logger.error("atlas entry %s failed: %s", house.key, exc)
                    failures.append((house.key, exc))
        else:
            clip = clip_provenance(cfg.clip, seed=cfg.clip_seed)
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(
                workers,
                mp_context=ctx,
                initializer=_worker_init,
                initargs=(cfg.clip, cfg.clip_seed),
            ) as pool:
                futures = {
                    pool.submit(
                        _worker_build,
                        house,
                        cfg,
                        str(out),
                        clip,
                        on_stale,
                        snap_samples,
                        snap_seed,
                    ): house.key
                    for house in items
                }
                for future in as_completed(futures):
                    key = futures[future]
                    try:
                        done(key, future.result())
                    except Exception as exc:
                        logger.error("atlas entry %s failed: %s", key, exc)
                        failures.append((key, exc))
    if failures:
        key, exc = failures[0]
        if len(failures) > 1:
            logger.error(
                "%d atlas entries failed: %s", len(failures), ", ".join(k for k, _ in failures)
            )
        raise exc
    return [results[k] for k in keys]
