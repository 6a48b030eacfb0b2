"""``hnr-viz``: pictures of houses, panoramas, feature clouds, RGB point clouds and training
curves.

Headless by default (open3d offscreen renderer and matplotlib's Agg to PNG); ``--show`` opens
the interactive open3d window instead. ``log`` draws a run's ``log.jsonl`` (any of the
trainings: CLIP, HNR, policy, waypoints) and, with ``--tensorboard``, converts it into
TensorBoard events (for runs made before the trainings wrote them).

Examples::

    hnr-viz demo --seed 0 --rooms 6 --out viz/          # house, map, panorama, both clouds
    hnr-viz house --seed 3 --rooms 4 --out viz/house.png
    hnr-viz house --mesh assets/simple_room.glb --out viz/simple_room.png
    hnr-viz map --mesh scans/stage.glb --up y --out viz/stage_map.png   # a y-up file
    hnr-viz map --seed 3 --rooms 4 --out viz/map.png
    hnr-viz panorama --seed 3 --rooms 4 --out viz/pano.png
    hnr-viz cloud viz/feature_cloud.npz --out viz/cloud.png   # FeatureCloud or RGBPointCloud
    hnr-viz log runs/hnr                                  # -> runs/hnr/curves.png
    hnr-viz log runs/hnr --tensorboard                    # + runs/hnr/tensorboard/ events
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import torch
import tyro

from hnr_taichi import checks
from hnr_taichi.cli import run_command

try:  # open3d needs system libraries (libusb, libgomp, EGL / Vulkan): report what is missing
    import open3d as o3d

    from hnr_taichi import geometry
    from hnr_taichi.feature_cloud import FeatureCloud, RGBPointCloud, lift_features
    from hnr_taichi.world import World
    from hnr_taichi.world.up_axis import parse_up
    from hnr_taichi.world.visualize import (
        OffscreenUnavailableError,
        mesh_to_open3d,
        panorama_strip,
        path_to_open3d,
        points_to_spheres,
        render_scene_png,
        show,
    )
except ImportError as _exc:  # pragma: no cover (depends on the machine)
    _IMPORT_ERROR: ImportError | None = _exc

    class OffscreenUnavailableError(RuntimeError):  # type: ignore[no-redef]
        """Stands in for the renderer's error where open3d cannot be imported."""

else:
    _IMPORT_ERROR = None

logger = logging.getLogger("hnr_taichi.cli.viz")


Verbose = Annotated[bool, tyro.conf.arg(aliases=("-v",))]
LogKind = Literal["clip", "hnr", "policy", "waypoints"]


@dataclass(frozen=True)
class VizOptions:
    """What every ``hnr-viz`` subcommand takes."""

    verbose: Verbose = False  # debug logging

    def __post_init__(self) -> None:
        pass


@dataclass(frozen=True)
class WorldOptions(VizOptions):
    """The house to draw: generated from a seed, or a mesh file."""

    seed: int = 0  # house generator seed (and of the random points and paths)
    rooms: int = 4  # number of rooms of the generated house (2-8)
    mesh: Path | None = None  # load this mesh file instead of generating a house
    up: str = "auto"  # --mesh's up axis: auto, z, y, x, -z, -y, -x, or 9 numbers (a rotation)

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.integer("--rooms", self.rooms, minimum=2, maximum=8, wrong_type=ValueError)
        if _IMPORT_ERROR is None:
            parse_up(self.up)


@dataclass(frozen=True)
class ViewOptions(VizOptions):
    """The picture: its size and camera, or the interactive window."""

    width: int = 800  # picture width, pixels
    height: int = 600  # picture height, pixels
    eye: tuple[float, float, float] | None = None  # camera position (None: automatic)
    look_at: tuple[float, float, float] | None = None  # camera target (None: automatic)
    show: bool = False  # open the interactive open3d window instead of writing a PNG

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("width", "height"):
            checks.integer(f"--{name}", getattr(self, name), minimum=1, wrong_type=ValueError)


@dataclass(frozen=True)
class HouseViz(ViewOptions, WorldOptions):
    """Render a house mesh (ceilings removed) to PNG."""

    path: bool = False  # draw a random shortest path
    out: Path = Path("outputs/house.png")  # the PNG


@dataclass(frozen=True)
class MapViz(WorldOptions):
    """Top-down map PNG (rooms, objects, navigable region)."""

    path: bool = False  # draw a random shortest path
    ppm: float = 80.0  # pixels per metre of the map
    out: Path = Path("outputs/map.png")  # the PNG

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.number("--ppm", self.ppm, above=0, finite=False, what="pixels per metre > 0")


@dataclass(frozen=True)
class PanoramaViz(WorldOptions):
    """12-view RGB + depth strip at a random navigable point."""

    heading: float = 0.0  # heading of the first view, degrees
    resolution: int = 224  # side of each view, pixels
    out: Path = Path("outputs/panorama.png")  # the PNG

    def __post_init__(self) -> None:
        super().__post_init__()
        checks.integer("--resolution", self.resolution, minimum=1, wrong_type=ValueError)


@dataclass(frozen=True, kw_only=True)
class CloudViz(ViewOptions):
    """Render a saved FeatureCloud / RGBPointCloud .npz."""

    cloud: tyro.conf.Positional[Path]  # the .npz file (FeatureCloud or RGBPointCloud)
    colours: Literal["pca", "rgb"] = "pca"  # feature cloud colours: PCA of the features, or RGB
    out: Path = Path("outputs/cloud.png")  # the PNG


@dataclass(frozen=True, kw_only=True)
class LogViz(VizOptions):
    """Training curves of a run's log.jsonl (and TensorBoard events from it)."""

    run: tyro.conf.Positional[Path]  # run folder with log.jsonl, or the JSONL file
    out: Path | None = None  # the PNG (None: <run>/curves.png)
    kind: LogKind | None = None  # which training wrote the log (None: told by its fields)
    tensorboard: bool = False  # also convert the log into TensorBoard events
    tb_dir: Path | None = None  # events folder (None: <run>/tensorboard)
    overwrite: bool = False  # replace the event files already in --tb-dir


@dataclass(frozen=True)
class DemoViz(ViewOptions, WorldOptions):
    """Walk a path: panorama, map, both clouds, house PNGs."""

    out: Path = Path("outputs/viz")  # folder of the pictures and the two clouds


def _world(args: WorldOptions) -> World:
    if args.mesh is not None:
        return World.from_file(args.mesh, up=parse_up(args.up))
    return World.from_seed(args.seed, args.rooms)


def _demo_path(world: World, rng: np.random.Generator) -> np.ndarray:
    """A shortest path between two random navigable points far apart."""
    pts = world.sample_navigable_point(rng, 16)
    start = pts[0]
    far = max(pts[1:], key=lambda p: float(np.linalg.norm(p[:2] - start[:2])))
    return world.shortest_path(start, far)


def _emit(geoms: list, out: Path, args: ViewOptions) -> None:
    if args.show:
        show(geoms)
        return
    render_scene_png(geoms, out, args.width, args.height, eye=args.eye, centre=args.look_at)
    print(f"wrote {out}")


def cmd_house(args: HouseViz) -> None:
    world = _world(args)
    geoms = [mesh_to_open3d(world.mesh)]
    if args.path:
        path = _demo_path(world, np.random.default_rng(args.seed))
        geoms += [
            path_to_open3d(path + [0, 0, 0.1]),
            points_to_spheres(path[[0, -1]] + [0, 0, 0.1]),
        ]
    _emit(geoms, args.out, args)


def cmd_map(args: MapViz) -> None:
    from hnr_taichi.plots import save_figure, world_map_figure

    world = _world(args)
    path = _demo_path(world, np.random.default_rng(args.seed)) if args.path else None
    save_figure(world_map_figure(world, path, args.ppm, title=world.name), args.out)
    print(f"wrote {args.out}")


def cmd_log(args: LogViz) -> None:
    from hnr_taichi.plots import save_figure, training_log_figure
    from hnr_taichi.runlog import (
        SCHEMAS,
        clean_records,
        detect_schema,
        jsonl_to_tensorboard,
        log_series,
        read_log,
    )

    path = args.run if args.run.is_file() else args.run / "log.jsonl"
    records = read_log(path)
    schema = SCHEMAS[args.kind] if args.kind else detect_schema(records)
    kept, resumes = clean_records(records, schema)
    series = log_series(kept, schema)
    title = f"{path.parent} ({schema.name} training, {len(kept)} records)"
    out = args.out if args.out is not None else path.parent / "curves.png"
    save_figure(training_log_figure(series, schema.step_key, title, resumes), out)
    print(f"wrote {out} ({len(series)} curves)")
    if args.tensorboard:
        tb_dir, n = jsonl_to_tensorboard(path, args.tb_dir, schema, overwrite=args.overwrite)
        print(
            f"wrote {n} records as TensorBoard events to {tb_dir} (tensorboard --logdir {tb_dir})"
        )


def cmd_panorama(args: PanoramaViz) -> None:
    world = _world(args)
    p = world.sample_navigable_point(np.random.default_rng(args.seed))[0]
    res = world.render_panorama(p, math.radians(args.heading), resolution=args.resolution)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    panorama_strip(res.rgb, res.depth).save(args.out)
    print(f"wrote {args.out} (agent at {np.round(p, 2).tolist()})")


def cmd_cloud(args: CloudViz) -> None:
    if not args.cloud.is_file():
        raise ValueError(f"cloud: expected an existing .npz file, got {str(args.cloud)!r}")
    try:
        with np.load(args.cloud) as z:
            keys = set(z.files)
    except Exception as exc:
        raise ValueError(f"cloud: expected a readable .npz file, got {str(args.cloud)!r}") from exc
    if "features" in keys:
        pc = FeatureCloud.load(args.cloud).to_open3d(args.colours)
    else:
        pc = RGBPointCloud.load(args.cloud).to_open3d()
    _emit([pc], args.out, args)


def _patch_features(rgb: np.ndarray, depth: np.ndarray, grid: int) -> torch.Tensor:
    """Stand-in grid features without CLIP: per-region mean colour and colour spread,
    ``[n_views, grid, grid, 6]``. Only for pictures of the cloud machinery."""
    v, h, w, _ = rgb.shape
    x = torch.from_numpy(rgb.astype(np.float32) / 255.0)
    x = x.reshape(v, grid, h // grid, grid, w // grid, 3).permute(0, 1, 3, 2, 4, 5)
    x = x.reshape(v, grid, grid, -1, 3)
    return torch.cat([x.mean(3), x.std(3)], dim=-1)


def _below(pc: o3d.geometry.PointCloud, zmax: float) -> o3d.geometry.PointCloud:
    """The points of ``pc`` lower than ``zmax``."""
    keep = np.nonzero(np.asarray(pc.points)[:, 2] < zmax)[0]
    return pc.select_by_index(keep.tolist())


def cmd_demo(args: DemoViz) -> None:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    world = _world(args)
    rng = np.random.default_rng(args.seed)
    path = _demo_path(world, rng)
    # walk the path: a panorama every ~1 m
    seg = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    stops = np.interp(np.arange(0.0, s[-1] + 1e-9, 1.0), s, np.arange(len(path)))
    cloud = FeatureCloud.empty(6)
    rgb_cloud = RGBPointCloud.empty()
    for k, f in enumerate(stops):
        i = min(int(f), len(path) - 2)
        p = path[i] + (f - i) * (path[i + 1] - path[i])
        d = path[i + 1] - path[i]
        heading = math.atan2(d[1], d[0])
        res = world.render_panorama(p, heading, resolution=224, ids=False)
        poses = geometry.panorama_poses(p, heading)
        cloud.append(
            lift_features(_patch_features(res.rgb, res.depth, 7), res.depth, poses, step=k)
        )
        rgb_cloud.append(
            RGBPointCloud.from_rgbd(res.rgb, res.depth, poses, voxel_size=0.05), voxel_size=0.05
        )
        if k == 0:
            panorama_strip(res.rgb, res.depth).save(out / "panorama.png")
    cloud.save(out / "feature_cloud.npz")
    rgb_cloud.save(out / "rgb_cloud.npz")
    from hnr_taichi.plots import save_figure, world_map_figure

    save_figure(world_map_figure(world, path, title=world.name), out / "map.png")
    lifted = path + [0, 0, 0.1]
    view = {"width": args.width, "height": args.height}
    zmax = world.floor_z + 2.0  # hide ceiling points: the pictures look from above
    written = [out / "panorama.png", out / "map.png"]
    if args.show:
        show([mesh_to_open3d(world.mesh), path_to_open3d(lifted)])
        return
    written.append(
        render_scene_png(
            [_below(cloud.to_open3d("pca"), zmax), path_to_open3d(lifted)],
            out / "feature_cloud.png",
            point_size=6.0,
            **view,
        )
    )
    written.append(
        render_scene_png(
            [_below(rgb_cloud.to_open3d(), zmax), path_to_open3d(lifted)],
            out / "rgb_cloud.png",
            point_size=3.0,
            **view,
        )
    )
    written.append(
        render_scene_png(
            [
                mesh_to_open3d(world.mesh),
                path_to_open3d(lifted),
                points_to_spheres(lifted[[0, -1]]),
            ],
            out / "house.png",
            **view,
        )
    )
    for w in written:
        print(f"wrote {w}")
    print(
        f"feature cloud: {len(cloud)} points, RGB cloud: {len(rgb_cloud)} points, "
        f"path {s[-1]:.2f} m, {len(stops)} panoramas"
    )


COMMANDS: dict[str, type[VizOptions]] = {
    "house": HouseViz,
    "map": MapViz,
    "panorama": PanoramaViz,
    "cloud": CloudViz,
    "log": LogViz,
    "demo": DemoViz,
}
_RUNS = {
    HouseViz: cmd_house,
    MapViz: cmd_map,
    PanoramaViz: cmd_panorama,
    CloudViz: cmd_cloud,
    LogViz: cmd_log,
    DemoViz: cmd_demo,
}
_DESCRIPTION = (
    "Pictures of houses, panoramas, feature clouds, RGB point clouds and training curves "
    "(headless PNGs by default; --show opens the interactive open3d window)."
)


def _import_error_message(exc: ImportError) -> str:
    text = str(exc)
    libs = {
        "libusb": "libusb-1.0-0",
        "libgomp": "libgomp1",
        "libGL": "libgl1",
        "libEGL": "libegl1",
        "libvulkan": "libvulkan1",
    }
    missing = next((pkg for key, pkg in libs.items() if key in text), None)
    hint = f" Missing system library: install {missing}." if missing else ""
    return f"hnr-viz: cannot import open3d: {text}.{hint}"


def _verbose_after_subcommand(argv: Sequence[str]) -> list[str]:
    """``-v`` / ``--verbose`` before the subcommand (``hnr-viz -v map``) moved after it."""
    args = list(argv)
    lead = 0
    while lead < len(args) and args[lead] in ("-v", "--verbose"):
        lead += 1
    if lead and lead < len(args) and args[lead] in COMMANDS:
        return [args[lead], *args[:lead], *args[lead + 1 :]]
    return args


def _work(cfg: VizOptions) -> int:
    if _IMPORT_ERROR is not None and not isinstance(cfg, LogViz):  # pragma: no cover (machine)
        print(_import_error_message(_IMPORT_ERROR), file=sys.stderr)
        return 2
    logging.basicConfig(
        level=logging.DEBUG if cfg.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        _RUNS[type(cfg)](cfg)
    except OffscreenUnavailableError as exc:
        print(f"hnr-viz: {exc}", file=sys.stderr)
        return 2
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the subcommand and its options (generated from :data:`COMMANDS`' settings), draw;
    returns the exit status: 0; 2 with one line for a bad command line (or a machine whose
    open3d cannot import or render offscreen); 1 for input it cannot use."""
    args = _verbose_after_subcommand(sys.argv[1:] if argv is None else argv)
    return run_command("hnr-viz", COMMANDS, _work, args, description=_DESCRIPTION)


if __name__ == "__main__":
    raise SystemExit(main())
